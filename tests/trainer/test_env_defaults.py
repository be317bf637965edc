"""Settings the product picks per env (``trainer.defaults.ENV_PRODUCT_SETTINGS``): on
Humanoid-v5 ``preflab run`` and the worker fine-tune with a KL limit and the BC term kept,
which the Humanoid grid needed; on Hopper nothing changes; a value given explicitly wins."""

from __future__ import annotations

import json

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


def test_the_worker_takes_the_envs_settings_unless_the_experiment_sets_them(tmp_path):
    from trainer.worker import ExperimentWorker

    url = f"sqlite:///{tmp_path / 'preflab.db'}"
    upgrade(url)
    db = Database(Settings(data_dir=tmp_path / "data"), url=url)
    with db.session() as s:
        rows = [
            Experiment(name="walk", env_id="Humanoid-v5", config={}),
            Experiment(name="walk-told", env_id="Humanoid-v5", config={"bc_floor": 0.0, "ppo_target_kl": 0.05}),
            Experiment(name="hop", env_id="Hopper-v5", config={}),
            Experiment(name="hop-fall", env_id="Hopper-v5", config={"fallen_learned_reward": -2.0}),
        ]
        s.add_all(rows)
        s.flush()
        ids = [e.id for e in rows]
    walk, told, hop, hop_fall = (ExperimentWorker(db, i, data_dir=tmp_path / "data") for i in ids)
    assert walk.setting("bc_floor", 0.0) == ENV_PRODUCT_SETTINGS["Humanoid-v5"]["bc_floor"]
    assert walk.setting("ppo_target_kl", 0.0) == ENV_PRODUCT_SETTINGS["Humanoid-v5"]["ppo_target_kl"]
    assert told.setting("bc_floor", 0.0) == 0.0 and told.setting("ppo_target_kl", 0.0) == 0.05
    assert hop.setting("bc_floor", 0.0) == 0.0 and hop.setting("ppo_target_kl", 0.0) == 0.0
    # PPO's reward after a fall: the experiment's value, else the env's (none on Humanoid).
    assert hop_fall.setting("fallen_learned_reward", None) == -2.0
    assert walk.setting("fallen_learned_reward", None) is None
