"""A full disk while a checkpoint is written: a clear error, the previous checkpoint intact,
and once space is back the worker (or the run) resumes with nothing lost.

The disk is filled by injection (tests/reliability/fulldisk.py): Python's ``open`` hands
back files under the data directory whose writes fail with ``OSError(ENOSPC)`` once the
"disk" is full, the way a real full filesystem fails a ``write``.
"""

from __future__ import annotations

import errno
import json
import random
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import pytest

from tests.conftest import server_env, start_server
from tests.reliability.fulldisk import FullDisk

HERE = Path(__file__).resolve().parent


def _no_temporaries(directory: Path) -> list[str]:
    """Leftovers of interrupted writes under ``directory`` (hidden temporary names)."""
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*") if ".tmp" in p.name)


# --------------------------------------------------------------------------- PolicyBundle.save


def test_a_full_disk_while_saving_a_policy_keeps_the_old_files_whole(tmp_path, monkeypatch):
    from trainer.ppo import PPOConfig, load_bundle, new_bundle

    bundle = new_bundle("Hopper-v5", seed=0, config=PPOConfig(n_envs=1))
    target = tmp_path / "data" / "policy"
    bundle.save(target)
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    bundle.model.num_timesteps = 4096  # the next save differs from the one on disk
    disk = FullDisk(tmp_path / "data", monkeypatch)
    disk.fill_when(lambda p: "policy.zip" in p.name, room=2000)  # full part-way through the zip
    with pytest.raises(OSError) as caught:
        bundle.save(target)
    assert caught.value.errno == errno.ENOSPC, caught.value
    assert disk.failed, "the injected full disk was never hit"
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before  # untouched, no temporary left
    load_bundle(target, "Hopper-v5", seed=0).close()
    disk.free()
    bundle.save(target)
    again = load_bundle(target, "Hopper-v5", seed=0)
    assert again.model.num_timesteps == 4096
    again.close()
    bundle.close()


# --------------------------------------------------------------------------- the worker


def _labeller_thread(base: str, exp_id: int, token: str, stop: threading.Event, acked: list[int]) -> threading.Thread:
    """Answers every pair it is given (over HTTP) until stopped; records acknowledged label ids."""

    def work() -> None:
        rng = random.Random(0)
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
            while not stop.is_set():
                a = c.get(f"/api/v1/experiments/{exp_id}/next").json()["assignment"]
                if a is None:
                    stop.wait(0.2)
                    continue
                choice = rng.choice(["left", "right", "equal"])
                r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice})
                assert r.status_code in (200, 201), r.text
                acked.append(r.json()["id"])

    t = threading.Thread(target=work, daemon=True)
    t.start()
    return t


@pytest.mark.slow
def test_a_full_disk_at_each_worker_checkpoint_is_explained_and_resumed_from(sqlite_url, tmp_path, tiny_demos,
                                                                               monkeypatch, caplog):
    """The disk fills while the worker writes the reward model, then the next policy, then
    state.json; each time it stops with a clear message, the last checkpoint is whole, and
    the next start (space back) carries on. At the end: one round done, every label kept,
    no clip or pair twice."""
    from app.db import Database
    from app.models import Clip, Round, WorkerState
    from app.settings import Settings
    from sqlalchemy import func, select
    from tests.e2e.test_worker_e2e import TINY, _assert_no_duplicates, _export_ids, _setup
    from trainer.ppo import load_bundle
    from trainer.reward_model import RewardModel
    from trainer.worker import DiskFullError, ExperimentWorker

    data_dir = tmp_path / "data"
    server = start_server(sqlite_url, data_dir, tmp_path / "uvicorn.log")
    exp_id, admin, token = _setup(sqlite_url, data_dir, tiny_demos, rounds=2)
    db = Database(Settings(data_dir=data_dir), url=sqlite_url)
    stop, acked = threading.Event(), []
    labeller = _labeller_thread(server.url, exp_id, token, stop, acked)
    disk = FullDisk(data_dir, monkeypatch)
    root = data_dir / "experiments" / str(exp_id)

    def state() -> dict:
        return json.loads((root / "state.json").read_text())  # always whole JSON

    def phase() -> tuple[str, str | None]:
        with db.read_session() as s:
            row = s.get(WorkerState, exp_id)
            return row.phase, row.worker_id

    def worker() -> ExperimentWorker:
        return ExperimentWorker(db, exp_id, data_dir=data_dir, heartbeat_seconds=1.0)

    try:
        # 1. Full while writing round 1's policy after PPO, in `preflab worker` itself (a
        #    subprocess whose disk fills up the same way).
        code = (
            f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
            "from pathlib import Path\nfrom fulldisk import FullDisk\n"
            f"disk = FullDisk(Path({str(data_dir)!r}))\n"
            "disk.fill_when(lambda p: '/checkpoints/round_001/.policy.zip' in str(p))\n"
            "from preflab.cli import app\n"
            "app(['worker', '--experiment', 'hop'])\n"
        )
        result = subprocess.run([sys.executable, "-c", code], env=server_env(sqlite_url, data_dir, MUJOCO_GL="egl"),
                                capture_output=True, text=True, timeout=300)
        out = result.stdout + result.stderr
        assert result.returncode == 1, out[-3000:]
        assert "disk is full" in out and "Free space" in out and "start the worker again" in out, out[-3000:]
        assert "Traceback" not in out, out[-3000:]
        assert str(data_dir) in out and "round 1: PPO" in out  # where, and in which step
        assert state()["completed_round"] == 0
        assert not (root / "checkpoints" / "round_001" / "policy.zip").exists()
        load_bundle(root / "checkpoints" / "round_000", "Hopper-v5", seed=0).close()  # the last checkpoint
        text, holder = phase()
        assert "disk full" in text and "restart the worker" in text and holder is None, text

        # 2. Space back; full again while writing the round's reward model (after the policy).
        disk.fill_when(lambda p: "/checkpoints/round_001/reward_model/reward_model.pt" in str(p))
        with pytest.raises(DiskFullError, match="disk is full"):
            worker().run()
        assert any("disk is full" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)
        assert state()["completed_round"] == 0
        load_bundle(root / "checkpoints" / "round_000", "Hopper-v5", seed=0).close()
        assert "disk full" in phase()[0]

        # 3. Space back; full while writing state.json after the round's files were saved.
        disk.fill_when(lambda p: p.name.startswith(".state.json"))
        with pytest.raises(DiskFullError, match="state.json"):
            worker().run()
        assert state()["completed_round"] == 0  # the old state, whole
        load_bundle(root / "checkpoints" / "round_001", "Hopper-v5", seed=0).close()
        RewardModel.load(root / "checkpoints" / "round_001" / "reward_model")

        # 4. Space back for good: the worker redoes the round and finishes the run.
        disk.free()
        worker().run()
        assert state()["completed_round"] == 2
        assert phase()[0].startswith("finished"), phase()
        assert _no_temporaries(root) == []
        assert len(disk.failed) >= 2
        stop.set()
        labeller.join(30)
        exported = _export_ids(server.url, admin, exp_id)
        assert len(exported) == len(set(exported))
        assert set(acked) <= set(exported), "an acknowledged label was lost"
        _assert_no_duplicates(db, exp_id)
        with db.read_session() as s:
            per_round = dict(
                s.execute(
                    select(Round.index, func.count(Clip.id)).join(Clip, Clip.round_id == Round.id)
                    .where(Round.experiment_id == exp_id).group_by(Round.index)
                ).all()
            )
            done = s.scalars(select(Round.index).where(Round.experiment_id == exp_id, Round.status == "done")).all()
        assert per_round == {0: TINY["segments_per_round"], 1: TINY["segments_per_round"]}, per_round
        assert list(done) == [0, 1]
    finally:
        stop.set()
        disk.free()
        server.stop()
        db.dispose()


# --------------------------------------------------------------------------- trainer/loop/rundir.py state


def test_a_full_disk_while_writing_the_run_state_keeps_the_old_state(tmp_path, monkeypatch):
    """``preflab run`` commits each round with state.json (temporary name + rename): a full
    disk while writing it leaves the previous state, from which the run resumes."""
    from trainer.loop.rundir import STATE_FILE, RunFiles

    out = tmp_path / "run"
    out.mkdir()
    r = RunFiles(out)
    r.write_state({"completed_round": 1, "wall_time_s": 10.0})
    disk = FullDisk(out, monkeypatch)
    disk.fill_when(lambda p: STATE_FILE in p.name, room=5)
    with pytest.raises(OSError) as caught:
        r.write_state({"completed_round": 2, "wall_time_s": 20.0})
    assert caught.value.errno == errno.ENOSPC
    assert json.loads((out / STATE_FILE).read_text())["completed_round"] == 1
    assert _no_temporaries(out) == []
    disk.free()
    r.write_state({"completed_round": 2, "wall_time_s": 20.0})
    assert json.loads((out / STATE_FILE).read_text())["completed_round"] == 2


# --------------------------------------------------------------------------- expert checkpoints


@pytest.mark.slow
def test_a_full_disk_while_checkpointing_an_expert_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    """``preflab expert train``: the disk fills while the 512-step checkpoint's model is
    written; the 256-step one stays the latest complete checkpoint, and a resumed run
    (space back) continues from it to the total."""
    from stable_baselines3 import PPO

    from trainer.experts import ExpertConfig, latest_checkpoint, train_expert

    tiny = {"n_steps": 256, "batch_size": 128, "n_epochs": 1, "policy_kwargs": {"net_arch": [16, 16]}}
    ckpt = tmp_path / "ckpt"
    disk = FullDisk(tmp_path, monkeypatch)
    disk.fill_when(lambda p: "expert_512_steps" in p.name and p.suffix == ".zip", room=3000)
    with pytest.raises(OSError) as caught:
        train_expert(ExpertConfig(env_id="Hopper-v5", out_dir=tmp_path / "a", total_timesteps=768, seed=1, algo="ppo",
                                  checkpoint_dir=ckpt, checkpoint_every=256, hyperparams=tiny, eval_episodes=1),
                     log=lambda s: None)  # fmt: skip
    assert caught.value.errno == errno.ENOSPC, repr(caught.value)
    latest = latest_checkpoint(ckpt)
    assert latest is not None and latest.timesteps == 256, latest
    PPO.load(latest.model, device="cpu")  # whole and loadable
    disk.free()
    result = train_expert(ExpertConfig(env_id="Hopper-v5", out_dir=tmp_path / "b", total_timesteps=768, seed=1, algo="ppo",
                                       checkpoint_dir=ckpt, checkpoint_every=256, resume=True, eval_episodes=1),
                          log=lambda s: None)  # fmt: skip
    assert result.timesteps == 768
    assert latest_checkpoint(ckpt).timesteps == 768
    assert _no_temporaries(ckpt) == [] and not list(ckpt.glob("tmp_*"))


@pytest.mark.slow
def test_preflab_run_on_a_full_disk_says_what_to_do_and_resumes(tmp_path, tiny_demos, monkeypatch):
    """The CLI: a full disk while round 1's policy is saved is a message (exit 1, no
    traceback) naming the directory and the way on; the same command then resumes."""
    from typer.testing import CliRunner

    from preflab.cli import app

    out = tmp_path / "run"
    args = ["run", "--out", str(out), "--demos", str(tiny_demos), "--labels", "8", "--steps", "1024", "--rounds", "2",
            *(f"--set={kv}" for kv in ("n_envs=1", "ppo_n_steps=256", "value_warmup_timesteps=256", "reward_epochs=3",
                                         "bc_updates=20", "eval_episodes=1", "segments_per_round=8", "n_demo_segments=0"))]  # fmt: skip
    disk = FullDisk(out.parent, monkeypatch)
    disk.fill_when(lambda p: "round_001" in str(p) and "policy.zip" in p.name)
    runner = CliRunner(env={"COLUMNS": "400"})
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    text = " ".join(result.output.split())
    assert "The disk is full" in text and str(out) in text and "run the same command again" in text, text
    assert "Traceback" not in result.output
    assert json.loads((out / "state.json").read_text())["completed_round"] == 0
    disk.free()
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.output
    assert "resuming" in again.output
    assert json.loads((out / "state.json").read_text())["completed_round"] == 2
