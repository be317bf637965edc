"""The experiment's lease (trainer/worker/lease.py) on a real SQLite file and a fresh
PostgreSQL database: a worker whose heartbeat is fresh keeps the experiment to itself;
one that went silent (killed) is waited out, so that a restarted worker resumes instead
of failing; and `preflab up` says which of the two it found."""

from __future__ import annotations

import datetime as dt
import logging
import re
import time
from collections.abc import Iterator

import pytest
import typer

from app.db import Database
from app.models import Experiment, WorkerState, utcnow
from app.settings import Settings
from trainer.worker.errors import WorkerLockedError
from trainer.worker.lease import Lease
from trainer.worker.progress import Progress


@pytest.fixture
def db(migrated_url: str, tmp_path) -> Iterator[Database]:
    database = Database(Settings(data_dir=tmp_path / "data"), url=migrated_url)
    with database.session() as s:
        s.add(Experiment(name="hop", env_id="Hopper-v5", config={}))
    yield database
    database.engine.dispose()


def held_by(db: Database, worker_id: str, silent_s: float, lease_left_s: float) -> None:
    """``worker_id`` holds experiment 1's lease, its last heartbeat ``silent_s`` ago."""
    now = utcnow()
    with db.session() as s:
        s.merge(
            WorkerState(
                experiment_id=1, worker_id=worker_id, phase="PPO round 2",
                heartbeat_at=now - dt.timedelta(seconds=silent_s),
                lease_until=now + dt.timedelta(seconds=lease_left_s),
            )
        )  # fmt: skip


def lease(db: Database, worker_id: str = "vm:2:new") -> Lease:
    return Lease(db, 1, "hop", worker_id, 60.0, Progress(db, 1, "hop", beat=lambda: None), stale_after=15.0)


def holder(db: Database) -> str | None:
    with db.read_session() as s:
        return s.get(WorkerState, 1).worker_id


def test_a_worker_beating_now_keeps_the_experiment(db: Database) -> None:
    held_by(db, "vm:1:live", silent_s=2, lease_left_s=58)
    started = time.monotonic()
    with pytest.raises(WorkerLockedError, match=r"being trained by worker vm:1:live .* wait 5[78] s"):
        lease(db).acquire()
    assert time.monotonic() - started < 5  # refused at once, not after waiting
    assert holder(db) == "vm:1:live"


def test_a_silent_worker_is_waited_out_and_its_lease_taken(db: Database, caplog) -> None:
    held_by(db, "vm:1:killed", silent_s=58, lease_left_s=2.0)
    started = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="preflab.worker"):
        lease(db).acquire()
    waited = time.monotonic() - started
    assert 1.0 <= waited < 10  # the lease's last ~2 s, not at once and not for long
    assert holder(db) == "vm:2:new"
    assert re.search(r"worker vm:1:killed last beat 5[89] s ago; waiting \d s for its lease to expire", caplog.text)


def test_a_silent_worker_that_beats_again_while_waited_for_keeps_it(db: Database) -> None:
    held_by(db, "vm:1:slow", silent_s=30, lease_left_s=1.0)
    waiting = lease(db)
    original = waiting._take_or_wait

    def beat_then_look() -> float | None:
        wait = original()
        if wait is not None:  # the holder comes back during the wait
            held_by(db, "vm:1:slow", silent_s=0, lease_left_s=60)
        return wait

    waiting._take_or_wait = beat_then_look  # type: ignore[method-assign]
    with pytest.raises(WorkerLockedError, match="being trained by worker vm:1:slow"):
        waiting.acquire()
    assert holder(db) == "vm:1:slow"


def test_preflab_up_refuses_a_live_worker_and_starts_after_a_silent_one(capsys) -> None:
    from preflab.commands.up import _check_existing

    now = dt.datetime.now(dt.UTC)

    def existing(silent_s: float) -> dict:
        lease_row = {"worker_id": "vm:1:w", "heartbeat_at": now - dt.timedelta(seconds=silent_s),
                     "lease_until": now + dt.timedelta(seconds=60 - silent_s)}  # fmt: skip
        return {"id": 1, "name": "hopper", "env_id": "Hopper-v5", "config": {}, "lease": lease_row}

    with pytest.raises(typer.Exit):
        _check_existing(existing(3), worker=True, new_only_options=False)
    assert "A trainer worker is already running for experiment 'hopper': vm:1:w" in capsys.readouterr().err
    _check_existing(existing(40), worker=True, new_only_options=False)
    said = capsys.readouterr().err
    assert "still leased to worker vm:1:w, silent for 40 s (stopped?)" in said and "in 20 s" in said
