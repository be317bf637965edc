"""The one configuration (``app.contract.settings``): presets resolved in one place,
validated with one model that the server imports without the trainer, documented from
that model."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.contract.settings import LearningSettings, SettingsError, experiment_problem, resolve
from preflab.cli import app

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def own_presets(tmp_path, monkeypatch):
    """presets.toml replaced by one the test writes (resolve reads it through ``presets``)."""
    import app.contract.settings as settings

    def write(text: str) -> None:
        path = tmp_path / "presets.toml"
        path.write_text(text)
        monkeypatch.setattr(settings, "PRESETS_FILE", path)
        settings.presets.cache_clear()

    yield write
    settings.presets.cache_clear()


def test_a_setting_comes_from_the_model_then_the_product_then_the_env_then_the_user(own_presets):
    own_presets(
        "[product]\nppo_lr = 2e-4\nbc_floor = 0.1\n"
        '[env."Hopper-v5"]\nbc_floor = 0.5\nppo_gamma = 0.98\n'
        '[env."Humanoid-v5"]\nppo_target_kl = 0.03\n'
    )
    hopper, humanoid, walker = resolve("Hopper-v5"), resolve("Humanoid-v5"), resolve("Walker2d-v5")
    model = LearningSettings()
    assert [s.ppo_lr for s in (hopper, humanoid, walker)] == [2e-4] * 3  # the product layer: every env
    assert (hopper.bc_floor, humanoid.bc_floor, walker.bc_floor) == (0.5, 0.1, 0.1)  # an env's own wins for it only
    assert (hopper.ppo_gamma, humanoid.ppo_gamma) == (0.98, model.ppo_gamma)
    assert (humanoid.ppo_target_kl, hopper.ppo_target_kl) == (0.03, model.ppo_target_kl)
    assert walker.ppo_n_epochs == model.ppo_n_epochs  # nobody set it: the model's default
    mine = resolve("Hopper-v5", {"bc_floor": 0.9, "fallen_learned_reward": "learned"})
    assert (mine.bc_floor, mine.ppo_gamma, mine.fallen_learned_reward) == (0.9, 0.98, None)  # the user wins
    # The baseline (the grid's) is the model's own defaults, no preset.
    assert resolve("Hopper-v5", preset="baseline") == LearningSettings(env_id="Hopper-v5")


def test_a_preset_naming_no_setting_is_refused_by_name(own_presets):
    own_presets('[env."Hopper-v5"]\nppo_learning_rate = 1e-4\n')
    with pytest.raises(SettingsError, match="ppo_learning_rate"):
        resolve("Hopper-v5")


def test_the_shipped_presets_resolve_for_every_env_preflab_trains():
    from app.contract.envs import MUJOCO_ENV_IDS
    from app.contract.settings import presets

    assert set(presets()) - {"product"} <= set(MUJOCO_ENV_IDS)  # no preset for an env nobody can train
    for env_id in MUJOCO_ENV_IDS:
        resolve(env_id)  # raises SettingsError naming any bad preset value
    # Round 1 on Hopper asks for at least 25 labels (an even split of 100 gives 10), none extra at 500.
    assert resolve("Hopper-v5", {"labels": 100}).round_labels() == [25, 9, 9, 9, 8, 8, 8, 8, 8, 8]
    assert resolve("Hopper-v5").round_labels() == [50] * 10


@pytest.mark.parametrize(
    ("config", "says"),
    [
        ({"labels_per_round": 30}, "replaced by labels"),
        ({"ppo_lr": float("nan")}, "ppo_lr"),
        ({"bc_floor": 1.5}, "bc_floor"),
        ({"skip_fallen_windows": 1}, "skip_fallen_windows"),
        ({"labels": 5, "rounds": 10}, "fewer than one per round"),
        ({"labels": 10, "first_round_labels": 0.5}, "later rounds"),
        ({"teacher": "oracle"}, "cannot be set on an experiment"),
        ({"preference_strength": "yes"}, "preference_strength"),
        ({"slight_preference_target": 0.5}, "slight_preference_target"),
        ({"slight_preference_target": 1.0}, "slight_preference_target"),
        ({"rollback": True}, "retired"),
        ("not an object", "must be an object"),
    ],
)
def test_an_experiment_config_the_worker_could_not_run_is_named(config, says):
    problem = experiment_problem("Hopper-v5", config)
    assert problem is not None and says in problem
    if isinstance(config, dict) and "teacher" not in config:
        with pytest.raises(SettingsError, match=says.split()[0]):
            resolve("Hopper-v5", config)


def test_the_server_side_imports_no_trainer_and_no_torch():
    """``app/`` never imports ``trainer/``; validating settings loads neither torch nor numpy."""
    offenders = []
    for path in (ROOT / "app").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] == "trainer"]
    assert offenders == []
    code = (
        "import sys; from app.contract.settings import experiment_problem; "
        "assert experiment_problem('Hopper-v5', {'labels': 300}) is None; "
        "print(sorted(m for m in ('torch', 'numpy', 'gymnasium', 'trainer') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_config_show_prints_what_a_run_resolves_to_and_refuses_bad_settings():
    runner = CliRunner()
    shown = runner.invoke(app, ["config", "show", "--env", "Humanoid-v5", "--set", "labels=250"])
    assert shown.exit_code == 0, shown.output
    assert json.loads(shown.output) == resolve("Humanoid-v5", {"labels": 250}).dump()
    bad = runner.invoke(app, ["config", "show", "--env", "Hopper-v5", "--set", "n_envs=0"])
    assert bad.exit_code == 2 and "n_envs" in bad.output
    neither = runner.invoke(app, ["config", "show"])
    assert neither.exit_code == 2 and "exactly one of" in neither.output


def test_the_configuration_reference_is_generated_from_the_model(tmp_path):
    runner = CliRunner()
    assert runner.invoke(app, ["config", "docs", "--check"]).exit_code == 0, "run `preflab config docs`"
    text = (ROOT / "docs" / "configuration.md").read_text()
    for name, field in LearningSettings.model_fields.items():
        assert f"`{name}`" in text and str(field.description).split("(")[0].strip()[:30] in text
    stale = tmp_path / "configuration.md"
    stale.write_text("old")
    assert runner.invoke(app, ["config", "docs", "--check", "--out", str(stale)]).exit_code == 1


def test_a_config_saved_before_settings_were_retired_still_resolves_with_its_own_values():
    # As an experiment stored before rollback, demo_prefs, ... left preflab: at "off" they say nothing.
    old = {"rollback": False, "demo_prefs": 0, "norm_random_steps": 0, "reward_disagreement": 0.0, "gold_rate": 0.3}
    assert experiment_problem("Hopper-v5", old) is None
    got = resolve("Hopper-v5", old)
    assert got.gold_rate == 0.3 and "rollback" not in got.model_dump()
