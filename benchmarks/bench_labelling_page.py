"""Labelling page latency: answer keypress -> both clips of the next pair playing.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_labelling_page.py --pairs 30 --think-ms 1500,300

Starts uvicorn on a fresh SQLite file in a temp dir, renders real Hopper-v5 clips with
``trainer.render``, gives every pair its own two files (so no clip is served from the
browser's cache), seeds the pairs through the admin API, then drives Debian's headless
Chromium (Playwright) through them with the keyboard. The page measures each switch
itself (``window.preflabStats``: ``performance`` time from the keydown event to both
videos firing ``playing``, and to both presenting a frame); this script prints the
distribution. ``--think-ms`` is how long the "labeller" watches each pair before
answering; a short one shows whether the two-pair look-ahead keeps up.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from preflab.serverproc import stop  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
STEPS = 188  # 1.5 s of Hopper-v5


def render_clips(out: Path, n: int) -> list[Path]:
    import gymnasium as gym

    from trainer.render import render_segment
    from trainer.types import Segment

    env = gym.make("Hopper-v5", terminate_when_unhealthy=False)
    paths = []
    for k in range(n):
        obs, _ = env.reset(seed=k)
        rng = np.random.default_rng(k)
        d = env.unwrapped.data
        rows: dict[str, list] = {"o": [], "a": [], "r": [], "q": [], "v": []}
        for _ in range(STEPS):
            a = (rng.uniform(-1, 1, 3) * (0.2 + 0.8 * (k % 4) / 3)).astype(np.float32)
            rows["o"].append(obs), rows["a"].append(a), rows["q"].append(d.qpos.copy()), rows["v"].append(d.qvel.copy())
            obs, r, *_ = env.step(a)
            rows["r"].append(r)
        seg = Segment(*(np.asarray(rows[x]) for x in "oarqv"), env_id="Hopper-v5")
        paths.append(render_segment(seg, out / f"src-{k}.mp4"))
    env.close()
    return paths


def start_server(tmp: Path) -> tuple[subprocess.Popen, str, str]:
    from app.db import upgrade

    db_url = f"sqlite:///{tmp / 'preflab.db'}"
    upgrade(db_url)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PREFLAB_DATABASE_URL=db_url, PREFLAB_DATA_DIR=str(tmp / "data"), PREFLAB_DEV="1",
               PREFLAB_SECRET="bench-secret")
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "app.main:app_factory", "--port", str(port), "--log-level", "warning"],
        env=env, cwd=ROOT,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return proc, url, db_url
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("uvicorn did not start")


def seed(url: str, db_url: str, data_dir: Path, sources: list[Path], pairs: int, name: str) -> tuple[int, str]:
    from app.auth import create_labeller
    from app.db import Database
    from app.settings import Settings

    db = Database(Settings(), url=db_url)
    with db.session() as s:
        _, admin = create_labeller(s, f"admin-{name}", role="admin")
    db.dispose()
    (data_dir / "clips").mkdir(parents=True, exist_ok=True)
    with httpx.Client(base_url=url + "/api/v1", headers={"Authorization": f"Bearer {admin}"}, timeout=30) as api:
        exp = api.post("/experiments", json={"name": name, "env_id": "Hopper-v5", "description": "bench"}).json()["id"]
        token = api.post("/labellers", json={"name": f"bench-{name}"}).json()["token"]
        specs = []
        for i in range(2 * pairs):
            rel = f"clips/{name}-{i}.mp4"
            shutil.copy(sources[i % len(sources)], data_dir / rel)
            specs.append({"key": f"{name}-{i}", "video_path": rel, "n_steps": STEPS, "fps": 30.0})
        ids = [c["id"] for c in api.post(f"/experiments/{exp}/clips", json={"clips": specs}).json()["data"]]
        comps = [{"clip_a_id": ids[2 * k], "clip_b_id": ids[2 * k + 1], "priority": float(pairs - k)} for k in range(pairs)]
        api.post(f"/experiments/{exp}/comparisons", json={"comparisons": comps}).raise_for_status()
    return exp, token


def drive(browser, url: str, exp: int, token: str, pairs: int, think_ms: int) -> dict:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    page.goto(f"{url}/t/{token}?next=/label/{exp}")
    keys = ["ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown"]
    prev = None
    for k in range(pairs):
        snap = page.wait_for_function(
            """(prev) => { const s = window.preflabSnapshot && window.preflabSnapshot();
                 return s && s.comparisonId !== prev && !s.left.paused && !s.right.paused
                   && s.left.readyState >= 3 && s.right.readyState >= 3 ? s : null; }""",
            arg=prev, timeout=30_000,
        ).json_value()
        prev = snap["comparisonId"]
        page.wait_for_timeout(think_ms)
        page.keyboard.press(keys[k % len(keys)])
    page.wait_for_function("() => window.preflabStats.outbox && window.preflabStats.outbox.pending === 0", timeout=30_000)
    stats = page.evaluate("() => window.preflabStats")
    ctx.close()
    return stats


def summary(values: list[float]) -> str:
    if not values:
        return "n=0"
    v = sorted(values)
    p = lambda q: v[min(len(v) - 1, int(round(q * (len(v) - 1))))]  # noqa: E731
    return f"n={len(v)} p50={statistics.median(v):.0f} ms p95={p(0.95):.0f} ms max={v[-1]:.0f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--think-ms", default="1500,300", help="comma-separated watch times before each answer")
    args = ap.parse_args()
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"{CHROMIUM} missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    print(f"machine: {platform.node()}, {os.cpu_count()} cores, Chromium headless, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        sources = render_clips(tmp, 8)
        proc, url, db_url = start_server(tmp)
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=CHROMIUM, headless=True,
                    args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                          "--disable-component-update", "--no-first-run"],
                )
                for think in (int(x) for x in args.think_ms.split(",")):
                    exp, token = seed(url, db_url, tmp / "data", sources, args.pairs, f"think{think}")
                    stats = drive(browser, url, exp, token, args.pairs, think)
                    print(f"think {think:>5} ms | answer -> both playing: {summary(stats['switchMs'])} | "
                          f"-> both first frames: {summary(stats['firstFrameMs'])} | first pair after load: {stats['initialMs']} ms"
                          f" | drift corrections: {stats['driftCorrections']}")
                browser.close()
        finally:
            stop(proc, grace_s=10)


if __name__ == "__main__":
    main()
