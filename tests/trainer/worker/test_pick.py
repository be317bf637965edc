"""The worker's policy pick and getting a policy out: a real worker (tiny budget, an oracle
teacher labelling over HTTP through a real uvicorn, a SQLite file) trains 2 rounds; after
each reward fit it scores every policy so far by the learned reward over that policy's
deterministic whole episodes (``best_policy.json``); ``preflab status`` names the pick, ``preflab policy
export`` copies a round's policy out and ``preflab policy eval`` prints its true return."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from app.db import Database
from app.models import Experiment, Metric, WorkerState
from app.settings import Settings, get_settings
from tests.conftest import start_server
from tests.e2e.test_worker_e2e import _setup, _teacher_thread

runner = CliRunner()
ROUNDS = 2


@dataclass
class Trained:
    url: str
    data_dir: Path
    exp_id: int
    root: Path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_demos) -> Trained:
    """One worker run of ROUNDS rounds (policies 0..ROUNDS), shared by this module's tests."""
    import torch

    from trainer.worker import ExperimentWorker

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("pick")
    url, data_dir = f"sqlite:///{tmp / 'preflab.db'}", tmp / "data"
    server = start_server(url, data_dir, tmp / "uvicorn.log")
    exp_id, admin, teacher = _setup(url, data_dir, tiny_demos, rounds=ROUNDS)
    _, stop, thread = _teacher_thread(server.url, exp_id, teacher, admin, data_dir)
    db = Database(Settings(data_dir=data_dir), url=url)
    try:
        ExperimentWorker(db, exp_id, data_dir=data_dir, heartbeat_seconds=1.0).run(max_seconds=240)
        with db.read_session() as s:
            phase = s.get(WorkerState, exp_id).phase
        assert phase.startswith("finished"), f"the worker did not finish its rounds: {phase}"
    finally:
        stop.set()
        thread.join(10)
        server.stop()
        db.dispose()
    return Trained(url, data_dir, exp_id, data_dir / "experiments" / str(exp_id))


@pytest.fixture
def cli(trained, monkeypatch):
    """Run ``preflab ...`` in-process against the trained experiment's database and data dir."""
    monkeypatch.setenv("PREFLAB_DATABASE_URL", trained.url)
    monkeypatch.setenv("PREFLAB_DATA_DIR", str(trained.data_dir))
    get_settings.cache_clear()

    def preflab(*args: str):  # type: ignore[no-untyped-def]
        from preflab.cli import app

        return runner.invoke(app, list(args))

    yield preflab
    get_settings.cache_clear()


def metrics(trained: Trained, name: str) -> dict[int | None, float]:
    db = Database(Settings(), url=trained.url)
    try:
        with db.read_session() as s:
            rows = s.execute(
                select(Metric.round_index, Metric.value).where(
                    Metric.experiment_id == trained.exp_id, Metric.name == name
                )
            ).all()
    finally:
        db.dispose()
    return dict(rows)


def clean_failure(result, code: int = 1) -> str:  # type: ignore[no-untyped-def]
    """The command failed with a message and ``code``, not with a traceback."""
    assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit), f"crashed: {result.exception!r}\n{result.output}"
    return " ".join(result.output.split())


@pytest.mark.slow
def test_the_finished_worker_ships_the_runs_learned_reward_pick(trained):
    """The worker's experiment directory is an ordinary run directory: the same pick as
    ``preflab run`` makes (``selection.json``: every policy scored by the final reward
    model over whole deterministic episodes), and ``best_policy.json`` says which one the
    experiment ships, for ``preflab policy export`` and the dashboard."""
    from trainer.worker import ExperimentWorker

    selection = json.loads((trained.root / "selection.json").read_text())
    chosen = selection.get("ppo_reward_pick") or selection
    pick = json.loads((trained.root / "best_policy.json").read_text())
    assert len(chosen["scores"]) == ROUNDS + 1 and all(np.isfinite(chosen["scores"]))
    assert pick["round"] == chosen["round"] == int(np.argmax(chosen["scores"]))
    assert pick["scores"] == chosen["scores"] and pick["reward_model_round"] == ROUNDS
    assert pick["method"] == "learned reward PPO trains on, over whole deterministic episodes"
    # Hopper's fallen reward makes the pick by PPO's reward differ from the raw one: made.
    assert chosen is selection["ppo_reward_pick"] and chosen["episode_steps"] == 1000
    assert metrics(trained, "best_round") == {None: float(pick["round"])}
    # Lost (a crash before it was written): a restarted worker finds the run complete and
    # writes it again, the same.
    (trained.root / "best_policy.json").unlink()
    db = Database(Settings(data_dir=trained.data_dir), url=trained.url)
    try:
        ExperimentWorker(db, trained.exp_id, data_dir=trained.data_dir, heartbeat_seconds=1.0).run(max_seconds=60)
    finally:
        db.dispose()
    assert json.loads((trained.root / "best_policy.json").read_text()) == pick


@pytest.mark.slow
def test_an_annealed_learning_rate_falls_over_the_experiments_steps(trained):
    """With ``ppo_lr_anneal`` each round's PPO updates at ``ppo_lr`` × (1 − steps so far ÷
    the run's step budget): the optimiser state saved with each policy shows the rate of
    its last update."""
    from tests.e2e.test_worker_e2e import TINY
    from trainer.ppo import load_bundle

    total = TINY["steps"]
    rates = []
    for r in range(1, ROUNDS + 1):
        bundle = load_bundle(trained.root / "checkpoints" / f"round_{r:03d}", "Hopper-v5", seed=0)
        rates.append(bundle.model.policy.optimizer.param_groups[0]["lr"])
        expected = 1e-4 * max(0.0, 1.0 - bundle.model.num_timesteps / total)
        bundle.close()
        assert rates[-1] == pytest.approx(expected, abs=1e-9)
    assert rates[0] < 1e-4 and rates[-1] < rates[0]


@pytest.mark.slow
def test_status_names_the_pick(trained, cli):
    best = json.loads((trained.root / "best_policy.json").read_text())["round"]
    result = cli("status", "-e", "hop")
    assert result.exit_code == 0, result.output
    assert f"best policy by learned reward: round {best}" in result.output


@pytest.mark.slow
def test_export_the_best_policy_then_evaluate_it(trained, cli, tmp_path):
    from trainer.ppo import load_bundle
    from trainer.loop.evaluation import evaluate_bundle

    best = json.loads((trained.root / "best_policy.json").read_text())["round"]
    out = tmp_path / "shipped"
    result = cli("policy", "export", "--experiment", "hop", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert f"exported round {best} of 'hop'" in result.output
    source = trained.root / "checkpoints" / f"round_{best:03d}"
    assert sorted(p.name for p in out.iterdir()) == ["policy.json", "policy.zip", "ppo_config.json", "vecnormalize.pkl"]
    assert (out / "policy.zip").read_bytes() == (source / "policy.zip").read_bytes()
    info = json.loads((out / "policy.json").read_text())
    assert info["experiment"] == "hop" and info["env_id"] == "Hopper-v5" and info["round"] == best
    assert "learned reward PPO trains on, over whole deterministic episodes" in info["chosen_by"]
    assert info["env_steps"] == int(metrics(trained, "env_steps")[best])

    result = cli("policy", "eval", "--dir", str(out), "--episodes", "2")
    assert result.exit_code == 0, result.output
    m = re.search(r"true return over 2 episodes of Hopper-v5 \(round (\d+) of 'hop'\): (-?[\d.]+) ± ([\d.]+)", result.output)
    assert m, result.output
    # The printed number is the exported policy's true return (same seeds, deterministic).
    bundle = load_bundle(source, "Hopper-v5", seed=0)
    mean, std = evaluate_bundle(bundle, "Hopper-v5", 2, seed=0)
    bundle.close()
    assert int(m[1]) == best and float(m[2]) == pytest.approx(mean, abs=0.06) and float(m[3]) == pytest.approx(std, abs=0.06)

    # --last and --round N pick those rounds.
    last = cli("policy", "export", "-e", "hop", "--out", str(tmp_path / "last"), "--last")
    assert last.exit_code == 0, last.output
    info = json.loads((tmp_path / "last" / "policy.json").read_text())
    assert info["round"] == ROUNDS and info["env_steps"] == int(metrics(trained, "env_steps")[ROUNDS]) > 0
    bc = cli("policy", "export", "-e", str(trained.exp_id), "--out", str(tmp_path / "bc"), "--round", "0")
    assert bc.exit_code == 0, bc.output
    info = json.loads((tmp_path / "bc" / "policy.json").read_text())
    assert info["round"] == 0 and info["env_steps"] == 0
    load_bundle(tmp_path / "bc", "Hopper-v5", seed=0).close()


@pytest.mark.slow
def test_export_without_a_pick_falls_back_to_the_last_round(trained, cli, tmp_path):
    pick = trained.root / "best_policy.json"
    aside = tmp_path / "best_policy.json"
    shutil.copy2(pick, aside)
    pick.unlink()
    try:
        result = cli("policy", "export", "-e", "hop", "--out", str(tmp_path / "out"))
    finally:
        shutil.copy2(aside, pick)
    assert result.exit_code == 0, result.output
    assert "No learned-reward pick yet" in result.output and f"last trained round, {ROUNDS}" in result.output
    info = json.loads((tmp_path / "out" / "policy.json").read_text())
    assert info["round"] == ROUNDS and "no learned-reward pick yet" in info["chosen_by"]


@pytest.mark.slow
def test_bad_input_says_what_to_do_and_writes_nothing(trained, cli, tmp_path):
    out = tmp_path / "out"
    text = clean_failure(cli("policy", "export", "-e", "nope", "--out", str(out)))
    assert "No experiment 'nope'" in text and "hop" in text
    text = clean_failure(cli("policy", "export", "-e", "hop", "--out", str(out), "--round", "7"))
    assert f"Round 7 of 'hop' has no policy yet; trained rounds: 0..{ROUNDS}" in text
    assert not out.exists()

    out.mkdir()
    (out / "notes.txt").write_text("mine")
    text = clean_failure(cli("policy", "export", "-e", "hop", "--out", str(out)))
    assert "exists and is not an empty directory" in text
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "mine"

    text = clean_failure(cli("policy", "export", "-e", "hop", "--out", str(tmp_path / "x"), "--best", "--last"), 2)
    assert "at most one of --round N, --best, --last" in text and not (tmp_path / "x").exists()

    # An experiment whose worker has not cloned policy 0 yet.
    db = Database(Settings(), url=trained.url)
    with db.session() as s:
        s.add(Experiment(name="fresh", env_id="Hopper-v5", description="", config={}))
    db.dispose()
    text = clean_failure(cli("policy", "export", "-e", "fresh", "--out", str(tmp_path / "y")))
    assert "'fresh' has no trained policy yet" in text and "preflab worker --experiment fresh" in text
    assert not (tmp_path / "y").exists()

    text = clean_failure(cli("policy", "eval", "--dir", str(out)))
    assert "is not an exported policy" in text and "preflab policy export" in text
    text = clean_failure(cli("policy", "eval", "--dir", str(tmp_path / "missing")))
    assert "is not an exported policy" in text


@pytest.mark.slow
def test_the_worker_runs_the_experiments_resolved_settings(trained):
    """The worker runs the product preset (PPO at 1e-4, ``app/contract/presets.toml``) with
    the experiment's own settings on top, saved whole as the run's config.json."""
    from app.contract.settings import resolve
    from tests.e2e.test_worker_e2e import TINY
    from trainer.ppo import load_bundle

    saved = json.loads((trained.root / "config.json").read_text())
    assert saved == resolve("Hopper-v5", {**TINY, "rounds": ROUNDS, "demos": saved["demos"]}).dump()
    assert saved["ppo_lr"] == 1e-4 and saved["fallen_learned_reward"] == -3.0
    for r in range(ROUNDS + 1):
        ppo = json.loads((trained.root / "checkpoints" / f"round_{r:03d}" / "ppo_config.json").read_text())
        assert ppo["learning_rate"] == 1e-4
    bundle = load_bundle(trained.root / "checkpoints" / f"round_{ROUNDS:03d}", "Hopper-v5", seed=0)
    try:
        assert bundle.model.learning_rate == 1e-4
    finally:
        bundle.close()
