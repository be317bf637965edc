"""Clip rendering speed: gymnasium's default renderer vs ``trainer.render``, side by side.

Both paths render the same segments (real rollouts, random actions) from saved
qpos/qvel, at the same size and the same real-time frame subsampling, and encode
with the same H.264 writer settings, so the ratio is the renderer's. A third line
shows ours without encoding, to split the cost.

    MUJOCO_GL=egl taskset -c 0 .venv/bin/python benchmarks/bench_render.py --clips 10

``taskset -c 0`` pins to one core (the target is >= 100 frames/s on one core). Besides
wall-clock frames/s it prints frames per CPU-second (this process, its llvmpipe threads
and the ffmpeg children), which stays meaningful on a machine shared with other jobs.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from trainer.render import Renderer  # noqa: E402
from trainer.types import Segment  # noqa: E402


def make_segment(env_id: str, seconds: float, seed: int) -> Segment:
    env = gym.make(env_id)
    base = env.unwrapped
    n = int(round(seconds / base.dt))
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "qpos", "qvel")}
    for _ in range(n):
        rows["qpos"].append(base.data.qpos.copy())
        rows["qvel"].append(base.data.qvel.copy())
        act = env.action_space.sample() * 0.3
        rows["obs"].append(obs)
        rows["act"].append(act)
        obs, rew, term, trunc, _ = env.step(act)
        rows["rew"].append(rew)
        if term or trunc:
            obs, _ = env.reset(seed=seed + 1000)
    env.close()
    a = {k: np.asarray(v) for k, v in rows.items()}
    return Segment(a["obs"], a["act"], a["rew"], a["qpos"], a["qvel"], env_id)


def encode(frames, path: Path, width: int, height: int, fps: int, preset: str) -> None:
    """The same writer settings as trainer.render, for the gymnasium baseline."""
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=fps, quality=None, codec="libx264", macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-preset", preset, "-crf", "23", "-threads", "1", "-movflags", "+faststart"],
    )  # fmt: skip
    w.send(None)
    for f in frames:
        w.send(np.ascontiguousarray(f))
    w.close()


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (ffmpeg encoders)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def bench_gymnasium(env_id: str, segs: list[Segment], out: Path, width: int, height: int, fps: int, preset: str):
    t0 = time.perf_counter()
    env = gym.make(env_id, render_mode="rgb_array", width=width, height=height)
    env.reset(seed=0)
    env.render()  # builds the viewer (GL context)
    setup = time.perf_counter() - t0
    base = env.unwrapped
    n_frames = 0
    c0, t0 = cpu_seconds(), time.perf_counter()
    for i, seg in enumerate(segs):
        idx = np.minimum(np.round(np.arange(int(round(seg.n_steps * base.dt * fps))) / (fps * base.dt)).astype(int), seg.n_steps - 1)

        def frames(seg: Segment = seg, idx: np.ndarray = idx):
            for k in idx:
                base.set_state(seg.qpos[k], seg.qvel[k])
                yield env.render()

        encode(frames(), out / f"gym_{env_id}_{i}.mp4", width, height, fps, preset)
        n_frames += len(idx)
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    env.close()
    return setup, n_frames, dt, cpu


def bench_ours(env_id: str, segs: list[Segment], out: Path, width: int, height: int, fps: int, preset: str, encode_: bool):
    t0 = time.perf_counter()
    renderer = Renderer(env_id, width=width, height=height, preset=preset)
    setup = time.perf_counter() - t0
    n_frames = 0
    c0, t0 = cpu_seconds(), time.perf_counter()
    for i, seg in enumerate(segs):
        if encode_:
            renderer.render_segment(seg, out / f"ours_{env_id}_{i}.mp4", fps=fps)
            n_frames += len(renderer.frame_indices(seg.n_steps, fps))
        else:
            n_frames += len(renderer.render_frames(seg, fps=fps))
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    renderer.close()
    return setup, n_frames, dt, cpu


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["Hopper-v5", "Humanoid-v5"])
    p.add_argument("--clips", type=int, default=10, help="clips per env and renderer")
    p.add_argument("--seconds", type=float, default=1.5, help="simulated length of each clip")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--preset", default="veryfast", help="x264 preset for both paths")
    args = p.parse_args()

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"# {platform.node()}, python {platform.python_version()}, cores usable: {affinity}, "
          f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}")  # fmt: skip
    print(f"# {args.clips} clips x {args.seconds} s per env, {args.width}x{args.height}, {args.fps} fps, x264 {args.preset}")
    print(f"{'env':<12} {'renderer':<26} {'setup s':>8} {'frames':>7} {'frames/s':>9} {'frames/cpu-s':>13} {'ms/clip':>8} {'speed-up':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for env_id in args.envs:
            segs = [make_segment(env_id, args.seconds, seed) for seed in range(args.clips)]
            rows = [
                ("gymnasium default + x264", bench_gymnasium(env_id, segs, out, args.width, args.height, args.fps, args.preset)),
                ("trainer.render + x264", bench_ours(env_id, segs, out, args.width, args.height, args.fps, args.preset, True)),
                ("trainer.render, no encode", bench_ours(env_id, segs, out, args.width, args.height, args.fps, args.preset, False)),
            ]
            base_fps = rows[0][1][1] / rows[0][1][2]
            for name, (setup, n, dt, cpu) in rows:
                fps = n / dt
                print(f"{env_id:<12} {name:<26} {setup:8.2f} {n:7d} {fps:9.1f} {n / cpu:13.1f} {1000 * dt / len(segs):8.0f} {fps / base_fps:8.1f}x")
            sizes = [p.stat().st_size for p in out.glob(f"ours_{env_id}_*.mp4")]
            print(f"{env_id:<12} mean clip size (ours): {np.mean(sizes) / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
