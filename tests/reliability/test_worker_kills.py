"""Kill the trainer worker (SIGKILL) at random points of its rounds, many times: it always
resumes, loses no label, duplicates no clip or pair, and finishes its rounds."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import pytest
from sqlalchemy import func, select

from app.db import Database
from app.models import Clip, Round, WorkerState
from app.settings import Settings
from tests.conftest import start_server
from tests.e2e.test_worker_e2e import (
    TINY,
    _assert_no_duplicates,
    _counts,
    _export_ids,
    _setup,
    _start_worker,
    _teacher_thread,
)

pytestmark = pytest.mark.slow

KILLS = 20
ROUNDS = 50  # far more than 20 kills can get through: the last worker is told when to stop


def _startup_scale() -> float:
    """How much slower than ~3 s this machine starts Python with torch, SB3 and MuJoCo
    (at least 1): the kill delays stretch by it, so that on a slow machine the kills still
    land after start-up and in the rounds, not all before the worker ever writes a state."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import torch, stable_baselines3, mujoco"], check=True)
    return max(1.0, (time.perf_counter() - t0) / 3.0)


def test_worker_survives_twenty_random_sigkills(sqlite_url, tmp_path, tiny_demos):
    rng = random.Random(1234)
    data_dir = tmp_path / "data"
    server = start_server(sqlite_url, data_dir, tmp_path / "uvicorn.log")
    exp_id, admin, teacher_token = _setup(
        sqlite_url, data_dir, tiny_demos, rounds=ROUNDS, labels=4 * ROUNDS, steps=1024 * ROUNDS
    )
    log = tmp_path / "worker.log"
    client, stop, thread = _teacher_thread(server.url, exp_id, teacher_token, admin, data_dir)
    db = Database(Settings(), url=sqlite_url)
    worker = None
    stages_killed_in: list[str] = []
    scale = _startup_scale()
    try:
        kills = 0
        while kills < KILLS:
            worker = _start_worker(sqlite_url, data_dir, log)
            # Python + torch start in ~3 s on a usual machine (``scale`` stretches the delays
            # where they start slower); kill anywhere from start-up to well into a round,
            # sometimes late enough that stages complete between kills.
            time.sleep(rng.choice([1.5, 3.0, 4.5, 6.0, 9.0, 12.0]) * scale)
            assert worker.poll() is None, f"the worker exited on its own: {log.read_text()[-3000:]}"
            state = data_dir / "experiments" / str(exp_id) / "state.json"
            if state.exists():
                st = json.loads(state.read_text())
                stages_killed_in.append(f"after round {st['completed_round']}")
            else:
                stages_killed_in.append("start")
            worker.send_signal(signal.SIGKILL)
            worker.wait(10)
            kills += 1
            # A killed worker's lease stays live until it expires; expire it now rather than
            # waiting a minute per kill (the refusal itself is tested in tests/e2e).
            with db.session() as s:
                row = s.get(WorkerState, exp_id)
                if row is not None and row.heartbeat_at is not None:
                    row.lease_until = row.heartbeat_at
        assert kills == KILLS, f"the run finished after {kills} kills; make it longer"
        state = json.loads((data_dir / "experiments" / str(exp_id) / "state.json").read_text())
        final = int(state["completed_round"]) + 1
        worker = _start_worker(sqlite_url, data_dir, log, "--max-rounds", str(final))
        worker.wait(timeout=600)
        assert worker.returncode == 0, log.read_text()[-3000:]
        c = _counts(db, exp_id)
        assert c["rounds_done"] >= final, c
        stop.set()
        thread.join(10)
        acknowledged = {label["id"] for label in client.submitted}
        assert acknowledged <= set(_export_ids(server.url, admin, exp_id)), "an acknowledged label was lost"
        _assert_no_duplicates(db, exp_id)
        with db.read_session() as s:
            per_round = s.execute(
                select(Round.index, func.count(Clip.id))
                .join(Clip, Clip.round_id == Round.id)
                .where(Round.experiment_id == exp_id)
                .group_by(Round.index)
            ).all()
        assert sorted(i for i, _ in per_round) == list(range(final))  # policies 0..final-1 were labelled
        assert all(n == TINY["segments_per_round"] for _, n in per_round), per_round
        print(f"killed {kills} times, in stages: {stages_killed_in}")
        assert len(set(stages_killed_in)) >= 3, f"the kills hit too few distinct rounds: {stages_killed_in}"
    finally:
        stop.set()
        if worker is not None and worker.poll() is None:
            worker.kill()
        server.stop()
        db.dispose()
