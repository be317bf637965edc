"""End to end: the real server (uvicorn) and the real worker as separate processes on one
database, a synthetic teacher labelling over HTTP; then the same with the worker SIGKILLed
mid-round and restarted."""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select

from app.db import Database
from app.models import Clip, Comparison, Experiment, Label, Metric, Round, WorkerState, utcnow
from app.settings import Settings
from tests.conftest import make_admin, server_env, start_server

pytestmark = pytest.mark.slow

TINY = {
    "labels": 8,  # 4 a round
    "rounds": 2,
    "steps": 1024,
    "first_round_min_labels": 0,  # round 1 too asks for 4, not Hopper's 25
    "segments_per_round": 5,
    "segment_seconds": 0.4,
    "min_labels": 2,
    "max_backlog": 12,
    "n_envs": 1,
    "ppo_n_steps": 256,
    "value_warmup_timesteps": 256,
    "value_rewarmup_timesteps": 0,
    "bc_updates": 20,
    "bc_batch_size": 2000,
    "eval_episodes": 1,
    "reward_epochs": 5,
    "val_fraction": 0.5,  # with a handful of labels, still some held out for validation
    "poll_seconds": 0.5,
    "clip_width": 160,
    "clip_height": 120,
}


def _setup(db_url: str, data_dir: Path, demos: Path, **overrides) -> tuple[int, str, str]:
    """Experiment + admin + teacher labeller; returns (experiment id, admin token, teacher token)."""
    from app.auth import create_labeller

    admin = make_admin(db_url)
    db = Database(Settings(), url=db_url)
    with db.session() as s:
        exp = Experiment(
            name="hop", env_id="Hopper-v5", description="hop forward", config=dict(TINY, demos=str(demos), **overrides)
        )
        s.add(exp)
        s.flush()
        exp_id = exp.id
        _, teacher = create_labeller(s, "oracle-teacher")
    db.dispose()
    return exp_id, admin, teacher


def _start_worker(db_url: str, data_dir: Path, log: Path, *args: str) -> subprocess.Popen:
    env = server_env(db_url, data_dir, MUJOCO_GL="egl")
    return subprocess.Popen(
        [sys.executable, "-m", "preflab", "worker", "--experiment", "hop", *args],
        env=env,
        stdout=open(log, "ab"),
        stderr=subprocess.STDOUT,
    )


def _teacher_thread(base_url: str, exp_id: int, teacher_token: str, admin: str, data_dir: Path, pace: float = 0.0):
    from trainer.teacher_client import TeacherClient

    client = TeacherClient(
        base_url, exp_id, labeller_token=teacher_token, admin_token=admin, teacher="oracle", data_dir=data_dir,
        think_seconds=pace,
    )  # fmt: skip
    stop = threading.Event()
    thread = threading.Thread(target=client.run, args=(stop,), kwargs={"poll_seconds": 0.3}, daemon=True)
    thread.start()
    return client, stop, thread


def _wait(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None and not predicate():
            raise AssertionError(f"worker exited ({proc.returncode}) before {what}: {log.read_text()[-3000:] if log else ''}")
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}" + (f"; worker log: {log.read_text()[-3000:]}" if log else ""))


def _counts(db: Database, exp_id: int) -> dict[str, int]:
    with db.read_session() as s:
        def n(model):
            return s.scalar(select(func.count()).select_from(model).where(model.experiment_id == exp_id))

        done = s.scalar(
            select(func.count()).select_from(Round).where(Round.experiment_id == exp_id, Round.status == "done")
        )
        return {"clips": n(Clip), "pairs": n(Comparison), "labels": n(Label), "metrics": n(Metric), "rounds_done": done}


def _export_ids(base_url: str, admin: str, exp_id: int) -> list[int]:
    resp = httpx.get(
        f"{base_url}/api/v1/labels/export",
        params={"format": "jsonl", "experiment_id": exp_id},
        headers={"Authorization": f"Bearer {admin}"},
        timeout=30,
    )
    assert resp.status_code == 200, resp.text
    return [json.loads(line)["label_id"] for line in resp.text.splitlines() if line.strip()]


def _assert_no_duplicates(db: Database, exp_id: int) -> None:
    with db.read_session() as s:
        keys = s.scalars(select(Clip.key).where(Clip.experiment_id == exp_id)).all()
        videos = s.scalars(select(Clip.video_path).where(Clip.experiment_id == exp_id)).all()
        pairs = s.execute(select(Comparison.clip_a_id, Comparison.clip_b_id).where(Comparison.experiment_id == exp_id)).all()
    assert len(keys) == len(set(keys)) and len(videos) == len(set(videos)), "duplicated clips"
    unordered = [tuple(sorted(p)) for p in pairs]
    assert len(unordered) == len(set(unordered)), "duplicated pairs"


def test_worker_and_server_train_rounds_from_http_labels(db_url, tmp_path, tiny_demos):
    data_dir = tmp_path / "data"
    server = start_server(db_url, data_dir, tmp_path / "uvicorn.log")
    exp_id, admin, teacher_token = _setup(
        db_url, data_dir, tiny_demos, fallen_learned_reward=-2.5,  # not Hopper's preset (−3): the experiment's own wins
    )
    log = tmp_path / "worker.log"
    worker = _start_worker(db_url, data_dir, log)
    # Two seconds an answer: slow enough that the worker fits live between answers while a
    # round waits, with room for a slow (loaded) machine's live fits.
    client, stop, thread = _teacher_thread(server.url, exp_id, teacher_token, admin, data_dir, pace=2.0)
    db = Database(Settings(), url=db_url)
    try:
        worker.wait(timeout=400)
        assert worker.returncode == 0, log.read_text()[-3000:]
        c = _counts(db, exp_id)
        assert c["rounds_done"] >= 2, c
        assert c["clips"] == 2 * TINY["segments_per_round"], c  # policies 0 and 1 labelled, in rounds 1 and 2
        with db.read_session() as s:
            names = {m.name for m in s.scalars(select(Metric).where(Metric.experiment_id == exp_id))}
            rounds_with_return = s.scalars(
                select(Metric.round_index).where(Metric.experiment_id == exp_id, Metric.name == "true_return_mean")
            ).all()
            # Every clip's MP4 was on disk before its row was visible.
            for path in s.scalars(select(Clip.video_path).where(Clip.experiment_id == exp_id)):
                assert (data_dir / path).stat().st_size > 1000
            ws = s.get(WorkerState, exp_id)
            per_round = {
                (m.round_index, m.name): m.value for m in s.scalars(select(Metric).where(Metric.experiment_id == exp_id))
            }
        assert {"bc_return", "true_return_mean", "reward_val_acc", "return_corr", "labels_total"} <= names
        # Labels were used by a live fit as they came, not only once the round had them all.
        assert "preview_val_acc" in names
        for p in (0, 1):
            assert per_round[(p, "label_to_model_mean_s")] < per_round[(p, "seconds_wait")] / 2, per_round
        # ... and per label in the run directory, for benchmarks: every label the rounds used, once.
        with (data_dir / "experiments" / str(exp_id) / "label_latency.csv").open() as f:
            latency = list(csv.DictReader(f))
        with db.read_session() as s:
            label_ids = set(s.scalars(select(Label.id).where(Label.experiment_id == exp_id)))
        assert {int(row["label_id"]) for row in latency} <= label_ids and len(latency) >= TINY["labels"]
        assert len({row["label_id"] for row in latency}) == len(latency)
        assert {row["round"] for row in latency} == {"1", "2"}
        # The run's labels say who gave each (the reward fit weighs them by that labeller).
        with db.read_session() as s:
            labellers = {str(v) for v in s.scalars(select(Label.labeller_id).where(Label.experiment_id == exp_id))}
        with (data_dir / "experiments" / str(exp_id) / "labels.csv").open() as f:
            assert {row["labeller_id"] for row in csv.DictReader(f)} == labellers
        for p in (0, 1):
            waits = [float(row["wait_s"]) for row in latency if row["round"] == str(p + 1)]
            assert min(waits) >= 0 and abs(sum(waits) / len(waits) - per_round[(p, "label_to_model_mean_s")]) < 0.01
        assert sorted(rounds_with_return) == [0, 1, 2]
        # Where each round's time went, for the dashboard and benchmarks/bench_worker.py.
        assert per_round[(0, "seconds_bc")] > 0 and per_round[(0, "seconds_evaluate")] > 0
        for r in (1, 2):
            assert all(per_round[(r, f"seconds_{stage}")] > 0 for stage in ("rollout", "fit", "ppo", "evaluate")), per_round
        assert ws.worker_id is None and ws.phase.startswith("finished")
        # The experiment's reward after a fall is saved with every round's policy (PPO uses it).
        policies = sorted((data_dir / "experiments" / str(exp_id) / "checkpoints").glob("round_*"))
        assert len(policies) == 3
        assert all(json.loads((p / "ppo_config.json").read_text())["fallen_reward"] == -2.5 for p in policies)
        stop.set()
        thread.join(10)
        acknowledged = {label["id"] for label in client.submitted}
        # The label budget holds: the worker asked for 8 usable labels in all, no more (a
        # "can't tell", for a clip whose reward the teacher had not fetched yet, asks for one more).
        usable = {label["id"] for label in client.submitted if label["choice"] in ("left", "right", "equal")}
        assert len(usable) == TINY["labels"], [(label["id"], label["choice"]) for label in client.submitted]
        assert acknowledged <= set(_export_ids(server.url, admin, exp_id))
        _assert_no_duplicates(db, exp_id)
    finally:
        stop.set()
        if worker.poll() is None:
            worker.kill()
        server.stop()
        db.dispose()


def test_worker_killed_mid_round_resumes_without_loss_or_duplicates(sqlite_url, tmp_path, tiny_demos):
    data_dir = tmp_path / "data"
    server = start_server(sqlite_url, data_dir, tmp_path / "uvicorn.log")
    exp_id, admin, teacher_token = _setup(sqlite_url, data_dir, tiny_demos, steps=4096)
    log = tmp_path / "worker.log"
    client, stop, thread = _teacher_thread(server.url, exp_id, teacher_token, admin, data_dir)
    db = Database(Settings(), url=sqlite_url)
    state_path = data_dir / "experiments" / str(exp_id) / "state.json"
    try:
        worker = _start_worker(sqlite_url, data_dir, log)

        def in_round_1() -> bool:  # its labels are in: fitting, or in PPO
            done = state_path.exists() and json.loads(state_path.read_text()).get("completed_round") == 0
            return done and _counts(db, exp_id)["labels"] >= TINY["labels"] // 2

        _wait(in_round_1, 300, "round 1's labels", worker, log)
        time.sleep(1.0)
        worker.send_signal(signal.SIGKILL)
        worker.wait(10)
        before = _counts(db, exp_id)
        # While the lease's holder beats (as a live worker's would), a second worker must refuse ...
        beating = threading.Event()

        def beat() -> None:
            while not beating.wait(1.0):
                with db.session() as s:
                    s.get(WorkerState, exp_id).heartbeat_at = utcnow()

        beater = threading.Thread(target=beat, daemon=True)
        beater.start()
        try:
            refused = subprocess.run(
                [sys.executable, "-m", "preflab", "worker", "--experiment", "hop", "--max-seconds", "5"],
                env=server_env(sqlite_url, data_dir),
                capture_output=True,
                text=True,
                timeout=120,
            )
        finally:
            beating.set()
            beater.join(10)
        assert refused.returncode != 0 and "being trained by worker" in refused.stderr
        # ... and once the killed worker has been silent a while, a restarted worker waits
        # out its lease (30 s left here: longer than the worker takes to start) and finishes the run.
        with db.session() as s:
            state = s.get(WorkerState, exp_id)
            state.heartbeat_at = utcnow() - dt.timedelta(seconds=50)
            state.lease_until = utcnow() + dt.timedelta(seconds=30)
        worker = _start_worker(sqlite_url, data_dir, log)
        worker.wait(timeout=400)
        assert worker.returncode == 0, log.read_text()[-3000:]
        said = log.read_text()
        assert "last beat" in said and "for its lease to expire" in said
        after = _counts(db, exp_id)
        assert after["rounds_done"] >= 2 and after["labels"] >= before["labels"]
        stop.set()
        thread.join(10)
        acknowledged = {label["id"] for label in client.submitted}
        assert acknowledged <= set(_export_ids(server.url, admin, exp_id)), "a label was lost"
        _assert_no_duplicates(db, exp_id)
        with db.read_session() as s:
            per_round = s.execute(
                select(Round.index, func.count(Clip.id)).join(Clip, Clip.round_id == Round.id).where(
                    Round.experiment_id == exp_id
                ).group_by(Round.index)
            ).all()
        assert all(n == TINY["segments_per_round"] for _, n in per_round), per_round
    finally:
        stop.set()
        if worker.poll() is None:
            worker.kill()
        server.stop()
        db.dispose()


def test_a_lone_labeller_who_skips_keeps_getting_new_pairs(sqlite_url, tmp_path, tiny_demos):
    """Skipped pairs stay open for others, but they must not fill the worker's backlog:
    with one labeller who skips everything, the worker tops the queue up with new pairs."""
    data_dir = tmp_path / "data"
    server = start_server(sqlite_url, data_dir, tmp_path / "uvicorn.log")
    exp_id, _, token = _setup(sqlite_url, data_dir, tiny_demos, rounds=1, labels=12, segments_per_round=6)
    log = tmp_path / "worker.log"
    worker = _start_worker(sqlite_url, data_dir, log)
    seen: set[int] = set()
    try:
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
            deadline = time.monotonic() + 120
            # 6 clips make 15 possible pairs; the round asks for 12 labels at first.
            while time.monotonic() < deadline and len(seen) < 10:
                a = c.get(f"/api/v1/experiments/{exp_id}/next").json()["assignment"]
                if a is None:
                    assert worker.poll() is None, log.read_text()[-3000:]
                    time.sleep(0.3)
                    continue
                seen.add(a["comparison_id"])
                r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "skip"})
                assert r.status_code in (200, 201), r.text
        assert len(seen) >= 10, f"only {len(seen)} pairs were offered to a labeller who skips (worker log: {log})"
    finally:
        worker.terminate()
        worker.wait(30)
        server.stop()
