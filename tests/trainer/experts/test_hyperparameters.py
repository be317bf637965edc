"""An expert run's settings (``trainer.experts.hyperparameters``): the algorithm and its
settings per env, ``ExpertConfig``'s validation, and the CLI refusing bad options and
settings before anything trains."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.experts.support import ENV, flat
from trainer.experts import latest_checkpoint

runner = CliRunner()


def test_default_algorithm_and_settings_per_env() -> None:
    from trainer.experts import default_algo, default_hyperparams

    assert default_algo("Hopper-v5") == "ppo" and default_algo("Humanoid-v5") == "sac"
    sac = default_hyperparams("Humanoid-v5")
    assert sac == sac | {"learning_starts": 10_000, "batch_size": 256, "buffer_size": 1_000_000, "learning_rate": 3e-4,
                         "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1}  # fmt: skip
    assert sac["policy_kwargs"] == {"net_arch": [256, 256]}
    td3 = default_hyperparams("Humanoid-v5", "td3")
    assert td3["learning_rate"] == 1e-3 and td3["policy_kwargs"] == {"net_arch": [400, 300]}
    assert default_hyperparams("Hopper-v5")["n_steps"] == 2048  # PPO, as before


def test_cli_names_bad_algorithms_and_settings(tmp_path: Path, sac_run: Path) -> None:
    base = ["expert", "train", "--env", ENV, "--out", str(tmp_path / "e")]
    res = runner.invoke(app, [*base, "--algo", "foo"])
    assert res.exit_code == 2 and "unknown algorithm 'foo'; use one of ppo, sac, td3" in flat(res.output)
    res = runner.invoke(app, [*base, "--algo", "sac", "--param", "learning_strats=10"])
    assert res.exit_code == 2 and "SAC has no setting 'learning_strats'" in flat(res.output)
    res = runner.invoke(app, [*base, "--param", "oops"])
    assert res.exit_code == 2 and "is not KEY=VALUE" in flat(res.output)
    res = runner.invoke(app, [*base, "--final-model", "worst"])
    assert res.exit_code == 2 and "use best or last" in flat(res.output)
    assert not (tmp_path / "e").exists()  # nothing was started

    resume = [*base, "--checkpoints", str(sac_run / "ckpt"), "--resume", "--steps", "400"]
    res = runner.invoke(app, [*resume, "--algo", "td3"])
    assert res.exit_code == 2 and "are a sac run, not td3; resume with --algo sac" in flat(res.output)
    res = runner.invoke(app, [*resume, "--param", "learning_starts=5"])
    assert res.exit_code == 2 and "keeps the settings it started with" in flat(res.output)
    res = runner.invoke(app, [*base, "--algo", "sac", "--checkpoints", str(sac_run / "ckpt")])
    assert res.exit_code == 2 and "already holds checkpoints; add --resume" in flat(res.output)
    assert latest_checkpoint(sac_run / "ckpt").timesteps == 300  # the refused commands touched nothing


def test_cli_train_reports_bad_input_with_exit_code_2(tmp_path: Path, tiny_expert: Path) -> None:
    res = runner.invoke(app, ["expert", "train", "--env", "Hoper-v5", "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "unknown gymnasium env id" in flat(res.output)
    res = runner.invoke(app, ["expert", "train", "--env", "Hopper-v5", "--out", str(tmp_path / "e"), "--resume"])
    assert res.exit_code == 2 and "no checkpoint to resume" in flat(res.output)
    used = tiny_expert.parent / "ckpt"
    res = runner.invoke(app, ["expert", "train", "--env", "Hopper-v5", "--out", str(tmp_path / "e"), "--checkpoints", str(used)])
    assert res.exit_code == 2 and "already holds checkpoints; add --resume" in flat(res.output)


def test_an_unknown_env_id_is_refused_up_front_with_the_nearest_known_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """(tests/app/test_cli.py checks the same for the other commands.)"""
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["expert", "train", "--env", "Hoper-v5", "--out", "never-written"])
    assert r.exit_code == 2, r.output
    assert "unknown gymnasium env id 'Hoper-v5' (did you mean 'Hopper-v5'?)" in " ".join(r.output.replace("│", " ").split())
    assert not Path("never-written").exists()
