"""An expert run's settings (``trainer.experts.hyperparameters``): the algorithm and its
settings per env, ``ExpertConfig``'s validation, and the CLI refusing bad options and
settings before anything trains."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest
from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.experts.support import ENV, flat
from trainer.experts import (
    ExpertConfig,
    ExpertSettingsError,
    PPOSettings,
    SACSettings,
    TD3Settings,
    check_settings,
    latest_checkpoint,
    resolve_hyperparams,
)

runner = CliRunner()


def config(tmp_path: Path, **settings) -> ExpertConfig:
    return ExpertConfig(**{"env_id": ENV, "out_dir": tmp_path / "out", "total_timesteps": 1000, **settings})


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


@pytest.mark.parametrize(("algo", "model"), [("ppo", PPOSettings), ("sac", SACSettings), ("td3", TD3Settings)])
def test_each_algorithm_takes_the_settings_sb3_takes_with_sb3s_defaults(algo: str, model: type) -> None:
    """The typed settings are SB3's constructor arguments (less the ones preflab sets
    itself) plus preflab's own; a newer SB3 that adds or renames one fails here."""
    import stable_baselines3

    sb3 = inspect.signature(getattr(stable_baselines3, algo.upper()).__init__).parameters
    fixed = {"self", "policy", "env", "seed", "device", "verbose", "_init_setup_model", "action_noise"}
    own = {"action_noise_std"} if algo == "td3" else set()
    assert set(model.model_fields) == (set(sb3) - fixed) | own
    for name, field in model.model_fields.items():
        if name not in own:
            assert field.default == sb3[name].default, name


def test_the_recorded_settings_are_the_envs_defaults_then_the_overrides_as_given() -> None:
    got = resolve_hyperparams("Humanoid-v5", "sac", {"learning_rate": 1, "train_freq": [4, "episode"], "batch_size": 128})
    # An int stays an int, [4, "episode"] a list (JSON has no tuples), and nothing unset is added.
    assert got["learning_rate"] == 1 and isinstance(got["learning_rate"], int)
    assert got["train_freq"] == [4, "episode"] and got["batch_size"] == 128
    assert set(got) == {"learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
                        "gradient_steps", "ent_coef", "target_update_interval", "policy_kwargs"}  # fmt: skip
    assert resolve_hyperparams("Hopper-v5", "ppo") == {"n_steps": 2048, "batch_size": 64, "n_epochs": 10, "gamma": 0.99,
                                                      "gae_lambda": 0.95, "learning_rate": 3e-4, "clip_range": 0.2,
                                                      "ent_coef": 0.0, "policy_kwargs": {}}  # fmt: skip


def test_a_misspelt_setting_is_refused_naming_it_and_the_algorithms_settings(tmp_path: Path) -> None:
    with pytest.raises(ExpertSettingsError, match=r"SAC has no setting 'learning_strats'; its settings: batch_size, "):
        config(tmp_path, algo="sac", hyperparams={"learning_strats": 10})
    # Checked against the algorithm the run uses: Hopper's default is PPO, which has no replay buffer.
    with pytest.raises(ExpertSettingsError, match="PPO has no setting 'buffer_size'"):
        config(tmp_path, hyperparams={"buffer_size": 10})
    with pytest.raises(ValueError, match="TD3 has no setting 'ent_coef'"):  # a ValueError, as before
        check_settings("td3", {"ent_coef": "auto"})


def test_a_setting_of_the_wrong_type_is_refused_naming_it_and_the_value(tmp_path: Path) -> None:
    cases = {
        "learning_starts": ("abc", "SAC setting 'learning_starts': Input should be a valid integer (got 'abc')"),
        "buffer_size": (1e6, "SAC setting 'buffer_size': Input should be a valid integer (got 1000000.0)"),
        "gamma": ("0.99", "SAC setting 'gamma': Input should be a valid integer or input should be a valid number"),
        "policy_kwargs": ([64, 64], "SAC setting 'policy_kwargs': Input should be a valid dictionary"),
    }
    for key, (value, message) in cases.items():
        with pytest.raises(ExpertSettingsError) as caught:
            config(tmp_path, algo="sac", hyperparams={key: value})
        assert message in str(caught.value), key
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_the_runs_own_settings_are_checked_too(tmp_path: Path) -> None:
    refused = {
        "total_timesteps": (0, "total_timesteps: Input should be greater than 0 (got 0)"),
        "seed": ("1", "seed: Input should be a valid integer (got '1')"),
        "algo": ("foo", "algo: unknown algorithm 'foo'; use one of ppo, sac, td3"),
        "final_model": ("worst", "final_model: Input should be 'best' or 'last' (got 'worst')"),
        "eval_every": (-1, "eval_every: Input should be greater than or equal to 0 (got -1)"),
        "checkpoint_evry": (10, "checkpoint_evry: no such setting; the settings: env_id, out_dir, total_timesteps"),
    }
    for key, (value, message) in refused.items():
        with pytest.raises(ExpertSettingsError) as caught:
            config(tmp_path, **{key: value})
        assert message in str(caught.value), key
    with pytest.raises(ExpertSettingsError, match="a resumed run keeps the settings it started with"):
        config(tmp_path, resume=True, hyperparams={"n_steps": 256})
    good = config(tmp_path, algo="SAC", out_dir=str(tmp_path / "e"))
    assert good.algo == "sac" and good.ckpt_dir == tmp_path / "e" / "checkpoints"
    assert config(tmp_path, checkpoint_dir=tmp_path / "c").ckpt_dir == tmp_path / "c"


def test_cli_refuses_a_mistyped_or_unknown_param_with_its_name(tmp_path: Path) -> None:
    base = ["expert", "train", "--env", ENV, "--out", str(tmp_path / "e"), "--algo", "sac"]
    res = runner.invoke(app, [*base, "--param", "learning_starts=lots"])
    assert res.exit_code == 2, res.output
    assert "--param" in res.output and "SAC setting 'learning_starts': Input should be a valid integer (got 'lots')" in flat(res.output)
    res = runner.invoke(app, [*base, "--param", "batch_size=64", "--param", "tua=0.01"])
    assert res.exit_code == 2 and "SAC has no setting 'tua'; its settings:" in flat(res.output)
    assert not (tmp_path / "e").exists()  # nothing was started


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
