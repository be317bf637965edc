"""Browser fixtures: Debian's headless Chromium driven by Playwright, real MuJoCo clips,
and a helper that seeds an experiment through the admin REST API (as the trainer does).

The tests skip, saying why, when /usr/bin/chromium is missing (``apt-get install -y
chromium``); ``.ci/run`` installs it, so in CI they run.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

CHROMIUM = Path(os.environ.get("PREFLAB_CHROMIUM", "/usr/bin/chromium"))
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    # Hidden look-ahead videos and a test's background tab must not be throttled.
    "--autoplay-policy=no-user-gesture-required",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
]
N_CLIPS = 8
SEGMENT_STEPS = 188  # 1.5 s of Hopper-v5 (dt = 0.008 s)


@pytest.fixture(scope="session", autouse=True)
def chromium_path() -> Path:
    """Autouse, so a missing browser skips before any clip is rendered or server started."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: install Debian's Chromium with `apt-get install -y chromium` (the .ci/run script does)")
    return CHROMIUM


@pytest.fixture(scope="session")
def browser(chromium_path) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(chromium_path), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser) -> Iterator[object]:
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.js_errors = errors  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        context.close()


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


def _hopper_segments(n: int) -> list[object]:
    """``n`` different 1.5 s Hopper-v5 segments from random actions (seeded, no policy needed)."""
    import gymnasium as gym

    from trainer.types import Segment

    env = gym.make("Hopper-v5", terminate_when_unhealthy=False)
    segments = []
    try:
        for k in range(n):
            obs, _ = env.reset(seed=k)
            rng = np.random.default_rng(k)
            scale = 0.2 + 0.8 * (k % 4) / 3  # from gentle twitching to flailing: clips differ visibly
            data = env.unwrapped.data
            rows: dict[str, list[np.ndarray]] = {"obs": [], "actions": [], "rewards": [], "qpos": [], "qvel": []}
            for _ in range(SEGMENT_STEPS):
                action = (rng.uniform(-1, 1, 3) * scale).astype(np.float32)
                rows["obs"].append(obs)
                rows["actions"].append(action)
                rows["qpos"].append(data.qpos.copy())
                rows["qvel"].append(data.qvel.copy())
                obs, reward, *_ = env.step(action)
                rows["rewards"].append(np.float32(reward))
            segments.append(
                Segment(
                    obs=np.asarray(rows["obs"]),
                    actions=np.asarray(rows["actions"]),
                    true_rewards=np.asarray(rows["rewards"]),
                    qpos=np.asarray(rows["qpos"]),
                    qvel=np.asarray(rows["qvel"]),
                    env_id="Hopper-v5",
                    meta={"seed": k, "source": "tests/browser random actions"},
                )
            )
    finally:
        env.close()
    return segments


@pytest.fixture(scope="session")
def clip_files(tmp_path_factory) -> list[Path]:
    """Real H.264 MP4s rendered with MuJoCo by the trainer's renderer, once per session."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from trainer.render import render_segment

    out = tmp_path_factory.mktemp("clips")
    return [render_segment(seg, out / f"hopper-{k}.mp4") for k, seg in enumerate(_hopper_segments(N_CLIPS))]


@dataclass
class Seeded:
    """What a test seeded: ids to check the database against."""

    experiment_id: int
    labeller_id: int
    token: str
    clip_ids: list[int]
    comparison_ids: list[int] = field(default_factory=list)
    admin: dict[str, str] = field(default_factory=dict)


def seed(
    server,
    clip_files: list[Path],
    pairs: list[tuple[int, int]],
    *,
    description: str = "Hop forward as fast as possible.",
    missing: tuple[int, ...] = (),
    name: str = "hopper-test",
    config: dict | None = None,
) -> Seeded:
    """An experiment (with ``config``), a labeller and pairs of ``clip_files`` (by index), via the admin API.

    Clip files are copied into ``<data_dir>/clips/``; the indices in ``missing`` are
    registered but their file is not copied (a clip that fails to load).
    """
    from tests.conftest import make_admin

    admin_token = make_admin(server.database_url, name=f"admin-{name}")
    headers = {"Authorization": f"Bearer {admin_token}"}
    clips_dir = server.data_dir / "clips"
    clips_dir.mkdir(parents=True, exist_ok=True)
    with httpx.Client(base_url=server.url + "/api/v1", headers=headers, timeout=30) as api:
        body = {"name": name, "env_id": "Hopper-v5", "description": description, "config": config or {}}
        exp = api.post("/experiments", json=body)
        exp.raise_for_status()
        exp_id = exp.json()["id"]
        lab = api.post("/labellers", json={"name": f"labeller-{name}"})
        lab.raise_for_status()
        used = sorted({i for pair in pairs for i in pair})
        specs = []
        for i in used:
            rel = f"clips/{name}-{i}.mp4"
            if i not in missing:
                shutil.copy(clip_files[i], server.data_dir / rel)
            specs.append({"key": f"{name}-{i}", "video_path": rel, "n_steps": SEGMENT_STEPS, "fps": 30.0})
        clips = api.post(f"/experiments/{exp_id}/clips", json={"clips": specs})
        clips.raise_for_status()
        by_index = dict(zip(used, [c["id"] for c in clips.json()["data"]]))
        seeded = Seeded(exp_id, lab.json()["id"], lab.json()["token"], [by_index.get(i, -1) for i in range(len(clip_files))])
        seeded.admin = headers
        if pairs:
            # Descending priority: the queue hands them out in this order.
            body = {
                "comparisons": [
                    {"clip_a_id": by_index[a], "clip_b_id": by_index[b], "priority": float(len(pairs) - k)}
                    for k, (a, b) in enumerate(pairs)
                ]
            }
            comps = api.post(f"/experiments/{exp_id}/comparisons", json=body)
            comps.raise_for_status()
            seeded.comparison_ids = [c["id"] for c in comps.json()["data"]]
    return seeded
