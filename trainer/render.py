"""Headless clip rendering: a :class:`trainer.types.Segment` to a browser-playable MP4.

Clips are re-rendered from the MuJoCo state saved in the segment (``qpos``/``qvel``
before each step), so rendering never re-runs a policy. Speed matters: every PPO round
renders dozens of clips on a CPU (Mesa llvmpipe through EGL), so this module

- builds the MuJoCo model, scene and GL context once per env (:class:`Renderer`) and
  reuses them for every clip;
- turns off shadows, reflections and multisample anti-aliasing, which cost 4-10x on a
  software rasteriser and barely change a 320x240 frame, and uses coarser meshes for
  capsules and spheres;
- renders only the frames the video shows: sim steps are subsampled to ``fps`` frames
  per second of *simulated* time, so clips play in real time;
- encodes with x264's fast presets, one thread, straight from a pipe.

The camera follows the agent sideways at a fixed height (like gymnasium's default
view, but tracking), so that hopping height and falls stay visible relative to the
frame. Set ``MUJOCO_GL=egl`` (or ``osmesa``) before importing MuJoCo on a headless box.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trainer.types import Segment

if TYPE_CHECKING:
    import mujoco

# x264 presets from fastest to slowest that we allow: slower ones buy little at 320x240.
ENCODER_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium")


class RenderError(RuntimeError):
    """A segment cannot be rendered (wrong env, wrong state size, ffmpeg failed)."""


@dataclass(frozen=True)
class CameraSpec:
    """A camera that follows ``track_body`` horizontally, looking at it from the side.

    ``None`` fields are filled per env: the distance and elevation from gymnasium's
    default camera config for that env (e.g. Hopper 3 m, Humanoid 4 m) or the model's
    extent; the look-at height from the root's centre of mass in the initial pose; the
    tracked body is the first body under the world that can move freely or slide.
    """

    track_body: int | str | None = None
    distance: float | None = None
    elevation: float | None = None
    azimuth: float = 90.0  # looking along +y: an agent walking along +x moves left-to-right
    height: float | None = None
    follow: bool = True  # False: a fixed camera at the initial look-at point


def _env_model(env_id: str) -> tuple[mujoco.MjModel, float, dict[str, Any]]:
    """The env's MjModel, its control step (s) and gymnasium's default camera config."""
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as exc:  # gymnasium raises several types for unknown/broken ids
        raise RenderError(f"cannot make env {env_id!r} to render it: {exc}") from exc
    try:
        base = env.unwrapped
        model = getattr(base, "model", None)
        if model is None or not hasattr(base, "dt"):
            raise RenderError(f"{env_id!r} is not a MuJoCo env (no .unwrapped.model); only MuJoCo envs can be rendered")
        cam_cfg = dict(getattr(getattr(base, "mujoco_renderer", None), "default_cam_config", None) or {})
        return model, float(base.dt), cam_cfg
    finally:
        env.close()


def _free_root_body(model: mujoco.MjModel) -> int | None:
    """First body under the world whose joints let it translate (free or slide)."""
    import mujoco

    for body in range(1, model.nbody):
        if model.body_parentid[body] != 0:
            continue
        start, count = model.body_jntadr[body], model.body_jntnum[body]
        movable = (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        if any(int(t) in movable for t in model.jnt_type[start : start + count]):
            return body
    return None


class Renderer:
    """Renders segments of one env to frames and MP4s; build once, reuse for many clips.

    Building it (model, GL context, scene) takes about a second; a clip then takes
    tens of milliseconds. Not thread-safe: the GL context belongs to one thread.
    """

    def __init__(
        self,
        env_id: str,
        *,
        width: int = 320,
        height: int = 240,
        camera: CameraSpec | str | int | None = None,
        antialias: bool = False,
        preset: str = "veryfast",
        crf: int = 23,
    ) -> None:
        import mujoco

        if width < 16 or height < 16 or width % 2 or height % 2:
            raise ValueError(f"width and height must be even and >= 16 for H.264 yuv420p, got {width}x{height}")
        if preset not in ENCODER_PRESETS:
            raise ValueError(f"unknown x264 preset {preset!r}; use one of {ENCODER_PRESETS}")
        self.env_id = env_id
        self.width, self.height = width, height
        self.preset, self.crf = preset, int(crf)
        model, self.dt, cam_cfg = _env_model(env_id)
        self.model = model
        # Off-screen buffer must hold the frame; multisampling is the single largest
        # cost on llvmpipe (about 3x), so it is off unless asked for.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        model.vis.quality.offsamples = 4 if antialias else 0
        # Coarser capsule/sphere meshes: ~20-30% less CPU per frame (more for Humanoid's
        # many capsules), no visible difference at clip sizes.
        model.vis.quality.numslices = min(int(model.vis.quality.numslices), 12)
        model.vis.quality.numstacks = min(int(model.vis.quality.numstacks), 8)
        self.data = mujoco.MjData(model)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._option = mujoco.MjvOption()
        self._camera, self._track_body, self._fixed_lookat = self._make_camera(camera, cam_cfg)

    # ------------------------------------------------------------------ camera

    def _make_camera(
        self, camera: CameraSpec | str | int | None, cam_cfg: dict[str, Any]
    ) -> tuple[mujoco.MjvCamera, int | None, np.ndarray]:
        import mujoco

        model, data = self.model, self.data
        cam = mujoco.MjvCamera()
        if isinstance(camera, (str, int)) and not isinstance(camera, bool):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) if isinstance(camera, str) else camera
            if not 0 <= cam_id < model.ncam:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"{self.env_id} has no camera {camera!r}; its cameras are {names}")
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = cam_id
            return cam, None, np.zeros(3)
        spec = camera if isinstance(camera, CameraSpec) else CameraSpec()
        if isinstance(spec.track_body, str):
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec.track_body)
            if body < 0:
                raise ValueError(f"{self.env_id} has no body {spec.track_body!r} to track")
        elif isinstance(spec.track_body, int):
            if not 0 <= spec.track_body < model.nbody:
                raise ValueError(f"body id {spec.track_body} out of range [0, {model.nbody}) for {self.env_id}")
            body = spec.track_body
        else:
            body = _free_root_body(model)
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        # Look at the root's centre of mass in the initial pose: mid-height of a standing
        # figure, so a Humanoid is shown head to foot and a Hopper's hops stay in frame.
        lookat = np.array(data.subtree_com[body if body is not None else 0], dtype=np.float64)
        if spec.height is not None:
            lookat[2] = spec.height
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = float(spec.distance if spec.distance is not None else cam_cfg.get("distance", model.stat.extent))
        cam.elevation = float(spec.elevation if spec.elevation is not None else cam_cfg.get("elevation", -20.0))
        cam.azimuth = float(spec.azimuth)
        cam.lookat[:] = lookat
        return cam, (body if spec.follow else None), lookat

    # ------------------------------------------------------------------ frames

    def frame_indices(self, n_steps: int, fps: float) -> np.ndarray:
        """Which sim steps become video frames so the clip plays at real-time speed."""
        if n_steps <= 0:
            raise RenderError("cannot render an empty segment (0 steps)")
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        n_frames = max(1, round(n_steps * self.dt * fps))
        idx = np.round(np.arange(n_frames) / (fps * self.dt)).astype(np.int64)
        return np.minimum(idx, n_steps - 1)

    def _check(self, segment: Segment) -> None:
        if segment.env_id != self.env_id:
            raise RenderError(f"segment is from {segment.env_id!r} but this renderer is for {self.env_id!r}")
        nq, nv = self.model.nq, self.model.nv
        if segment.qpos.ndim != 2 or segment.qpos.shape[1] != nq:
            raise RenderError(f"segment qpos has shape {segment.qpos.shape}; {self.env_id} needs (T, {nq})")
        if segment.qvel.ndim != 2 or segment.qvel.shape[1] != nv or len(segment.qvel) != len(segment.qpos):
            raise RenderError(
                f"segment qvel has shape {segment.qvel.shape}; {self.env_id} needs ({len(segment.qpos)}, {nv})"
            )

    def iter_frames(self, qpos: np.ndarray, qvel: np.ndarray | None, indices: Iterable[int]) -> Iterator[np.ndarray]:
        """Yield one (H, W, 3) uint8 frame per index; the array is reused, copy to keep it."""
        import mujoco

        model, data, cam = self.model, self.data, self._camera
        buf = np.empty((self.height, self.width, 3), dtype=np.uint8)
        scene = self._renderer.scene
        for i in indices:
            data.qpos[:] = qpos[i]
            if qvel is not None:
                data.qvel[:] = qvel[i]
            mujoco.mj_forward(model, data)
            if self._track_body is not None:
                com = data.subtree_com[self._track_body]
                cam.lookat[0], cam.lookat[1] = com[0], com[1]
            mujoco.mjv_updateScene(model, data, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
            yield self._renderer.render(out=buf)

    def render_frames(self, segment: Segment, fps: float = 30) -> np.ndarray:
        """All video frames of ``segment`` as an (F, H, W, 3) uint8 array."""
        self._check(segment)
        idx = self.frame_indices(segment.n_steps, fps)
        return np.stack([f.copy() for f in self.iter_frames(segment.qpos, segment.qvel, idx)])

    # ------------------------------------------------------------------ video

    def render_segment(self, segment: Segment, out_path: str | Path, fps: float = 30) -> Path:
        """Write ``segment`` as an H.264/yuv420p MP4 with the index up front (``+faststart``).

        The file appears atomically: it is encoded to a temporary name in the same
        directory and renamed, so a web server never serves half a clip.
        """
        import imageio_ffmpeg

        self._check(segment)
        out_path = Path(out_path)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        idx = self.frame_indices(segment.n_steps, fps)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{out_path.stem}.", suffix=".tmp.mp4", dir=out_path.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (self.width, self.height),
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            fps=Fraction(fps).limit_denominator(1001),
            quality=None,
            codec="libx264",
            macro_block_size=2,  # sizes are checked even in __init__; never rescale
            ffmpeg_log_level="error",
            output_params=[
                "-preset", self.preset,
                "-crf", str(self.crf),
                "-threads", "1",
                "-movflags", "+faststart",
                "-f", "mp4",
            ],
        )  # fmt: skip
        try:
            writer.send(None)
            for frame in self.iter_frames(segment.qpos, segment.qvel, idx):
                writer.send(frame)
            writer.close()
        except Exception as exc:
            writer.close()
            tmp.unlink(missing_ok=True)
            if isinstance(exc, RenderError):
                raise
            raise RenderError(f"encoding {out_path} failed: {exc}") from exc
        tmp.replace(out_path)
        return out_path

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Free the GL context; the renderer cannot be used afterwards."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# One renderer per (env, size, camera) in this process: building one is the slow part.
_CACHE: dict[tuple[Any, ...], Renderer] = {}


def get_renderer(
    env_id: str, *, width: int = 320, height: int = 240, camera: CameraSpec | str | int | None = None
) -> Renderer:
    """A cached :class:`Renderer` for these settings (created on first use)."""
    key = (env_id, width, height, camera)
    renderer = _CACHE.get(key)
    if renderer is None:
        renderer = _CACHE[key] = Renderer(env_id, width=width, height=height, camera=camera)
    return renderer


def render_segment(
    segment: Segment,
    out_path: str | Path,
    *,
    width: int = 320,
    height: int = 240,
    fps: float = 30,
    camera: CameraSpec | str | int | None = None,
) -> Path:
    """Render ``segment`` to an MP4 at ``out_path`` (real-time playback at ``fps``)."""
    return get_renderer(segment.env_id, width=width, height=height, camera=camera).render_segment(
        segment, out_path, fps=fps
    )


def render_frames(
    segment: Segment,
    *,
    width: int = 320,
    height: int = 240,
    fps: float = 30,
    camera: CameraSpec | str | int | None = None,
) -> np.ndarray:
    """The frames :func:`render_segment` would encode, as an (F, H, W, 3) uint8 array."""
    return get_renderer(segment.env_id, width=width, height=height, camera=camera).render_frames(segment, fps=fps)


def thumbnail(segment: Segment, out_path: str | Path, *, width: int = 320, height: int = 240) -> Path:
    """Write the segment's middle frame as a PNG (poster image for a clip)."""
    import imageio.v3 as iio

    renderer = get_renderer(segment.env_id, width=width, height=height)
    renderer._check(segment)
    frame = next(iter(renderer.iter_frames(segment.qpos, segment.qvel, [segment.n_steps // 2]))).copy()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp.png")
    iio.imwrite(tmp, frame)
    tmp.replace(out_path)
    return out_path


__all__ = [
    "CameraSpec",
    "RenderError",
    "Renderer",
    "get_renderer",
    "render_frames",
    "render_segment",
    "thumbnail",
]
