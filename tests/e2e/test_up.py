"""`preflab up` on a fresh data dir: database, experiment, tokens, server, worker, teacher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.conftest import free_port
from tests.e2e.test_worker_e2e import TINY

pytestmark = pytest.mark.slow


def test_up_serves_real_clips_and_a_teacher_labels_them(tmp_path, tiny_demos):
    port = free_port()
    env = dict(os.environ)
    for key in ("PREFLAB_DATABASE_URL", "PREFLAB_SECRET", "PREFLAB_DEV"):
        env.pop(key, None)  # the embedded default: nothing configured but where to keep data
    env.update(PREFLAB_DATA_DIR=str(tmp_path / "data"), PREFLAB_PORT=str(port), MUJOCO_GL="egl")
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    log = tmp_path / "up.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "preflab", "up", "--teacher", "oracle", "--demos", str(tiny_demos), *sets],
        env=env,
        stdout=open(log, "wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (tmp_path / "data" / "tokens.json").exists():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.5)
        tokens = json.loads((tmp_path / "data" / "tokens.json").read_text())
        assert set(tokens) == {"operator", "labeller", "teacher-oracle"}
        admin = {"Authorization": f"Bearer {tokens['operator']}"}
        labels = 0
        while time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()[-3000:]
            try:
                resp = httpx.get(f"{base}/api/v1/labels/export", params={"format": "jsonl"}, headers=admin, timeout=5)
                labels = len([line for line in resp.text.splitlines() if line.strip()]) if resp.status_code == 200 else 0
            except httpx.HTTPError:
                pass
            if labels >= TINY["labels"] // TINY["rounds"]:
                break
            time.sleep(1)
        assert labels >= TINY["labels"] // TINY["rounds"], log.read_text()[-3000:]
        # The person's link signs in and the clip the page would play is a real MP4.
        with httpx.Client(base_url=base, follow_redirects=True) as browser:
            page = browser.get(f"/t/{tokens['labeller']}")
            assert page.status_code == 200
            clips = httpx.get(f"{base}/api/v1/experiments/1/clips", headers=admin).json()["data"]
            video = browser.get(f"/media/{clips[0]['video_path']}")
            assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
            assert video.content[4:8] == b"ftyp"
        out = log.read_text()
        assert f"{base}/t/{tokens['labeller']}" in out  # the URL to open is printed
        # ... once the server, the worker and the teacher all ran.
        assert "Trainer:        running" in out and "Teacher:        oracle, labelling" in out
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, log.read_text()[-3000:]


def test_up_refuses_a_broken_demo_file_before_starting_anything(tmp_path, tiny_demos):
    import numpy as np

    data = np.load(tiny_demos)
    arrays = {k: data[k].copy() for k in data.files}
    arrays["actions"][7, 1] = np.nan
    broken = tmp_path / "broken.npz"
    np.savez_compressed(broken, **arrays)
    env = dict(os.environ, PREFLAB_DATA_DIR=str(tmp_path / "data"))
    for key in ("PREFLAB_DATABASE_URL", "PREFLAB_SECRET", "PREFLAB_DEV"):
        env.pop(key, None)
    proc = subprocess.run(
        [sys.executable, "-m", "preflab", "up", "--demos", str(broken), "--port", str(free_port()), "--experiment", "broken"],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "'actions' holds NaN or infinite values at 1 step(s) (first: step 7, in episode 0)" in proc.stderr + proc.stdout
    assert "preflab is up" not in proc.stdout
    # Nothing stored: the checks run before the data dir, the database or an experiment is made.
    assert not (tmp_path / "data").exists()
