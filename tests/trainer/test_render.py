"""Clip rendering: real MuJoCo (EGL) frames and real H.264 files that a browser can play."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import re
import subprocess
from pathlib import Path

import gymnasium as gym
import imageio_ffmpeg
import numpy as np
import pytest

from trainer.render import CameraSpec, Renderer, RenderError, render_frames, render_segment
from trainer.types import Segment


def rollout_segment(env_id: str, n_steps: int, seed: int = 0, advance_x: float = 0.0) -> Segment:
    """Step the real env with random actions, recording the state before each step.

    ``advance_x`` moves the root forward by that many metres per step (a scripted state
    change), so a short segment covers several metres, as a fast hopper would.
    """
    env = gym.make(env_id)
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "actions", "rewards", "qpos", "qvel")}
    for _ in range(n_steps):
        if advance_x:
            qpos = base.data.qpos.copy()
            qpos[0] += advance_x
            base.set_state(qpos, base.data.qvel.copy())
        rows["qpos"].append(base.data.qpos.copy())
        rows["qvel"].append(base.data.qvel.copy())
        action = env.action_space.sample() * 0.3
        rows["obs"].append(obs)
        rows["actions"].append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        rows["rewards"].append(reward)
        if terminated or truncated:  # keep the clip going from a fresh start, as a rollout would
            obs, _ = env.reset(seed=seed + 1)
    env.close()
    arr = {k: np.asarray(v) for k, v in rows.items()}
    return Segment(arr["obs"], arr["actions"], arr["rewards"], arr["qpos"], arr["qvel"], env_id, {"seed": seed})


def agent_mask(frame: np.ndarray) -> np.ndarray:
    """Pixels of the orange-brown MuJoCo bodies (the floor is grey, the sky blue-grey)."""
    f = frame.astype(np.int32)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    return (r > 60) & (r > g + 20) & (g > b + 10)


def probe(path: Path) -> str:
    """ffmpeg's description of the file's streams (it prints them on stderr)."""
    proc = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    return proc.stderr


def top_level_atoms(path: Path) -> list[str]:
    data = path.read_bytes()
    atoms, pos = [], 0
    while pos + 8 <= len(data):
        size = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8].decode("latin-1")
        if size == 1:
            size = int.from_bytes(data[pos + 8 : pos + 16], "big")
        atoms.append(kind)
        if size < 8:
            break
        pos += size
    return atoms


@pytest.fixture(scope="module")
def hopper_renderer() -> Renderer:
    with Renderer("Hopper-v5") as renderer:
        yield renderer


def test_hopper_clip_is_browser_playable_h264_in_real_time(tmp_path: Path, hopper_renderer: Renderer) -> None:
    seg = rollout_segment("Hopper-v5", 188)  # 1.5 s at Hopper's 125 Hz
    out = hopper_renderer.render_segment(seg, tmp_path / "clips" / "a.mp4", fps=30)

    assert out == tmp_path / "clips" / "a.mp4" and out.stat().st_size > 1000
    info = probe(out)
    assert re.search(r"Video: h264", info), info
    assert "yuv420p" in info and "320x240" in info, info
    n_frames, secs = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n_frames == 45  # 188 steps * 0.008 s * 30 fps = 45.1
    assert secs == pytest.approx(1.5, abs=0.05)  # plays in real time
    atoms = top_level_atoms(out)
    assert "moov" in atoms and "mdat" in atoms
    assert atoms.index("moov") < atoms.index("mdat"), f"not faststart: {atoms}"
    assert not [p for p in out.parent.iterdir() if p != out], "temporary files were left behind"

    frames = np.stack(list(read_back(out)))
    assert frames.shape == (45, 240, 320, 3)
    for frame in frames[::11]:
        assert frame.std() > 20, "frame looks blank"
        assert agent_mask(frame).sum() > 100, "the agent is not visible"


def read_back(path: Path):
    """Decode the MP4 again with ffmpeg, as a player would."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    for raw in reader:
        yield np.frombuffer(raw, np.uint8).reshape(h, w, 3)


def test_camera_follows_the_hopper_over_several_metres(hopper_renderer: Renderer) -> None:
    seg = rollout_segment("Hopper-v5", 188, advance_x=0.03)  # 5.6 m in 1.5 s
    assert seg.qpos[-1, 0] - seg.qpos[0, 0] > 5.0
    frames = hopper_renderer.render_frames(seg)
    cols = [np.nonzero(agent_mask(f))[1].mean() for f in frames]
    assert max(abs(c - 160) for c in cols) < 50, f"agent drifted off centre: {cols[::5]}"

    # Control: the same segment seen by a camera that does not follow leaves the frame.
    with Renderer("Hopper-v5", camera=CameraSpec(follow=False)) as fixed:
        still = fixed.render_frames(seg)
    assert agent_mask(still[-1]).sum() < 20


def test_humanoid_clip_shows_the_whole_figure(tmp_path: Path) -> None:
    seg = rollout_segment("Humanoid-v5", 40)
    frames = render_frames(seg, fps=30)
    assert len(frames) == 18  # 40 steps * 0.015 s * 30 fps
    mask = agent_mask(frames[0])
    rows, cols = np.nonzero(mask)
    assert mask.sum() > 300
    # Head to foot inside the frame with a margin: nothing touches the borders.
    assert rows.min() > 5 and rows.max() < 235 and cols.min() > 5 and cols.max() < 315
    assert rows.max() - rows.min() > 60, "figure is too small to judge"
    out = render_segment(seg, tmp_path / "h.mp4")
    assert imageio_ffmpeg.count_frames_and_secs(str(out))[0] == 18


def test_fps_sets_how_many_sim_steps_become_frames(hopper_renderer: Renderer) -> None:
    seg = rollout_segment("Hopper-v5", 125)  # 1 s
    assert len(hopper_renderer.render_frames(seg, fps=10)) == 10
    assert len(hopper_renderer.render_frames(seg, fps=25)) == 25
    idx = hopper_renderer.frame_indices(125, 25)
    assert idx[0] == 0 and idx[-1] <= 124 and np.all(np.diff(idx) == 5)


def test_frames_follow_the_saved_state_not_a_replay(hopper_renderer: Renderer) -> None:
    seg = rollout_segment("Hopper-v5", 20)
    fallen = seg.qpos.copy()
    fallen[:, 1] = 0.3  # torso near the ground
    fallen[:, 2] = 1.4  # tipped over
    a = hopper_renderer.render_frames(seg)[0]
    b = hopper_renderer.render_frames(Segment(seg.obs, seg.actions, seg.true_rewards, fallen, seg.qvel, "Hopper-v5"))[0]
    rows_a, rows_b = np.nonzero(agent_mask(a))[0], np.nonzero(agent_mask(b))[0]
    assert rows_b.min() > rows_a.min() + 30, "a fallen hopper should not reach as high in the frame"


def test_bad_segments_are_refused_with_a_reason(tmp_path: Path, hopper_renderer: Renderer) -> None:
    seg = rollout_segment("Hopper-v5", 10)
    wrong = Segment(seg.obs, seg.actions, seg.true_rewards, seg.qpos[:, :3], seg.qvel, "Hopper-v5")
    with pytest.raises(RenderError, match=r"qpos has shape \(10, 3\).*\(T, 6\)"):
        hopper_renderer.render_segment(wrong, tmp_path / "x.mp4")
    other = Segment(seg.obs, seg.actions, seg.true_rewards, seg.qpos, seg.qvel, "Walker2d-v5")
    with pytest.raises(RenderError, match="Walker2d-v5"):
        hopper_renderer.render_segment(other, tmp_path / "y.mp4")
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="even"):
        Renderer("Hopper-v5", width=321)
    with pytest.raises(RenderError, match="not a MuJoCo env"):
        Renderer("CartPole-v1")
