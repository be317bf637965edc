"""Settings the product picks per env (``trainer.defaults.ENV_PRODUCT_SETTINGS``): on
Humanoid-v5 ``preflab run`` and the worker fine-tune with a KL limit and the BC term kept,
which the Humanoid grid needed; on Hopper PPO sees a low reward after a fall, its
learning rate is annealed to 0 over the run and round 1 asks for at least 25 labels; a
value given explicitly wins."""

from __future__ import annotations

import json
import re
import subprocess
import sys

from typer.testing import CliRunner

from app.db import Database, upgrade
from app.models import Experiment
from app.settings import Settings
from preflab.cli import app
from trainer.defaults import ENV_PRODUCT_SETTINGS

BC_ONLY = ["--method", "bc_only", "--bc-updates", "5", "--eval-episodes", "1"]


def _run_config(tmp_path, name, *args):
    out = tmp_path / name
    result = CliRunner().invoke(app, ["run", "--out", str(out), *BC_ONLY, *args])
    assert result.exit_code == 0, result.output
    return json.loads((out / "config.json").read_text())


def test_preflab_run_uses_humanoids_settings_there_and_lets_them_be_overridden(tmp_path):
    humanoid = ENV_PRODUCT_SETTINGS["Humanoid-v5"]
    assert humanoid["ppo_target_kl"] > 0 and humanoid["bc_floor"] > 0
    on_humanoid = _run_config(tmp_path, "h", "--env", "Humanoid-v5")
    assert on_humanoid["ppo_target_kl"] == humanoid["ppo_target_kl"]
    assert on_humanoid["bc_floor"] == humanoid["bc_floor"]
    told = _run_config(tmp_path, "h0", "--env", "Humanoid-v5", "--target-kl", "0", "--bc-floor", "0.25")
    assert told["ppo_target_kl"] == 0.0 and told["bc_floor"] == 0.25
    on_hopper = _run_config(tmp_path, "hop", "--env", "Hopper-v5")
    assert on_hopper["ppo_target_kl"] == 0.0 and on_hopper["bc_floor"] == 0.0
    # PPO's reward after a fall: −3 on Hopper, the learned reward as it is on Humanoid;
    # a number or 'learned' overrides it.
    assert on_hopper["fallen_learned_reward"] == ENV_PRODUCT_SETTINGS["Hopper-v5"]["fallen_learned_reward"] == -3.0
    assert on_humanoid["fallen_learned_reward"] is None
    assert _run_config(tmp_path, "hop-l", "--fallen-reward", "learned")["fallen_learned_reward"] is None
    assert _run_config(tmp_path, "hop-2", "--fallen-reward", "-2")["fallen_learned_reward"] == -2.0
    # PPO's learning rate annealed to 0 over the run: the env's product value, or as told.
    from trainer.defaults import lr_anneal_setting

    assert on_hopper["ppo_lr_anneal"] is lr_anneal_setting("Hopper-v5", None) is True
    assert on_humanoid["ppo_lr_anneal"] is False
    assert _run_config(tmp_path, "hop-na", "--no-lr-anneal")["ppo_lr_anneal"] is False
    assert _run_config(tmp_path, "h-a", "--env", "Humanoid-v5", "--lr-anneal")["ppo_lr_anneal"] is True
    # Round 1's labels: on Hopper at least 25 where an even split gives it fewer (100 or
    # 200 labels over 10 rounds), but never more than a quarter of them (40 labels: 10)
    # nor so many that a later round goes without (10 labels); nothing changed from 25 a
    # round up (the default 500); none elsewhere; as told.
    assert ENV_PRODUCT_SETTINGS["Hopper-v5"]["first_round_min_labels"] == 25
    assert on_hopper["first_round_labels"] == 0.0 and on_humanoid["first_round_labels"] == 0.0
    assert _run_config(tmp_path, "hop-100", "--labels", "100")["first_round_labels"] == 0.25
    assert _run_config(tmp_path, "hop-200", "--labels", "200")["first_round_labels"] == 0.125
    assert _run_config(tmp_path, "hop-40", "--labels", "40")["first_round_labels"] == 0.25
    assert _run_config(tmp_path, "hop-10", "--labels", "10")["first_round_labels"] == 0.0
    assert _run_config(tmp_path, "hop-told", "--labels", "100", "--first-round-labels", "0")["first_round_labels"] == 0.0
    assert _run_config(tmp_path, "h-100", "--env", "Humanoid-v5", "--labels", "100")["first_round_labels"] == 0.0
    for bad in ("low", "nan"):
        refused = CliRunner().invoke(app, ["run", "--out", str(tmp_path / f"bad-{bad}"), *BC_ONLY, "--fallen-reward", bad])
        flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", refused.output).split())  # typer's error box, flattened
        assert refused.exit_code == 2 and "neither a finite number nor 'learned'" in flat, flat
        assert not (tmp_path / f"bad-{bad}").exists()


def test_the_worker_takes_the_envs_settings_unless_the_experiment_sets_them(tmp_path):
    from trainer.defaults import fallen_reward_setting
    from trainer.worker import ExperimentWorker, WorkerConfig

    url = f"sqlite:///{tmp_path / 'preflab.db'}"
    upgrade(url)
    db = Database(Settings(data_dir=tmp_path / "data"), url=url)
    with db.session() as s:
        rows = [
            Experiment(name="walk", env_id="Humanoid-v5", config={}),
            Experiment(name="walk-told", env_id="Humanoid-v5", config={"bc_floor": 0.0, "ppo_target_kl": 0.05}),
            Experiment(name="hop", env_id="Hopper-v5", config={}),
            Experiment(name="hop-fall", env_id="Hopper-v5", config={"fallen_learned_reward": -2.0}),
            Experiment(name="hop-learned", env_id="Hopper-v5", config={"fallen_learned_reward": "learned"}),
        ]
        s.add_all(rows)
        s.flush()
        ids = [e.id for e in rows]
    walk, told, hop, hop_fall, hop_learned = (ExperimentWorker(db, i, data_dir=tmp_path / "data") for i in ids)
    assert walk.setting("bc_floor", 0.0) == ENV_PRODUCT_SETTINGS["Humanoid-v5"]["bc_floor"]
    assert walk.setting("ppo_target_kl", 0.0) == ENV_PRODUCT_SETTINGS["Humanoid-v5"]["ppo_target_kl"]
    assert told.setting("bc_floor", 0.0) == 0.0 and told.setting("ppo_target_kl", 0.0) == 0.05
    assert hop.setting("bc_floor", 0.0) == 0.0 and hop.setting("ppo_target_kl", 0.0) == 0.0
    # PPO's reward after a fall: the experiment's value (a number, or 'learned' for the
    # learned reward as it is), else the env's: −3 on Hopper, none on Humanoid.
    def fallen(worker):
        return fallen_reward_setting(worker.env_id, worker.config.fallen_learned_reward)

    assert fallen(hop) == -3.0 and fallen(hop_fall) == -2.0 and fallen(hop_learned) is None and fallen(walk) is None
    # The worker's first refit: on Hopper at least 25 labels, but never more than the
    # first round's clips can pair, and never fewer than a round's; another env or an
    # explicit value (0: labels_per_round) asks for what it says.
    from trainer.defaults import first_round_labels_setting as first

    assert first("Hopper-v5", None, 10) == 25 and first("Hopper-v5", None, 30) == 30
    assert first("Hopper-v5", None, 10, most=15) == 15 and first("Hopper-v5", None, 10, most=6) == 10
    assert first("Humanoid-v5", None, 10) == 10
    assert first("Hopper-v5", 0, 10) == 10 and first("Hopper-v5", 50, 10) == 50
    for bad, says in (("low", "must be a number or 'learned', not 'low'"), (True, "must be a number or 'learned', not True")):
        assert says in WorkerConfig.problem({"fallen_learned_reward": bad})
    assert WorkerConfig.problem({"fallen_learned_reward": "learned"}) is None


def test_the_product_settings_load_without_torch():
    """The worker's poll loop and the CLI read these settings before any training starts;
    importing them (and the label budget they use) must not pull in torch or numpy."""
    code = (
        "import sys, trainer.defaults, trainer.labels; "
        "print(sorted(m for m in ('torch', 'numpy', 'stable_baselines3') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
