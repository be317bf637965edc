"""An env's default demos made at first use from its bundled expert (Humanoid-v5's
``demos.toml``): collected once into the cache, whole episodes at the expert's level, a
progress bar on the command line, another file when the recipe changes."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import trainer.demos as demos_module
from preflab.cli import app
from trainer.demos import RECIPE_FILE, bundled_demos_path, bundled_recipe, default_demos_problem
from trainer.experts import bundled_expert_dir
from trainer.types import Demos

ENV = "Humanoid-v5"
torch.set_num_threads(1)
runner = CliRunner()


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "cache"
    monkeypatch.setenv("PREFLAB_CACHE_DIR", str(path))
    return path


def small_assets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, episodes: int) -> Path:
    """A copy of the bundled Humanoid assets whose recipe asks for ``episodes`` episodes."""
    assets = tmp_path / "assets"
    shutil.copytree(bundled_expert_dir(ENV), assets / "humanoid-v5")
    recipe = assets / "humanoid-v5" / RECIPE_FILE
    recipe.write_text(re.sub(r"(?m)^episodes = \d+", f"episodes = {episodes}", recipe.read_text()))
    monkeypatch.setattr(demos_module, "ASSETS_DIR", assets)
    return assets


def test_humanoid_ships_a_recipe_not_a_file_and_its_demos_are_whole_expert_episodes(cache: Path) -> None:
    """The real recipe, collected as `preflab up --env Humanoid-v5` does at first use:
    the issue asks for default demos at ≥ 5,000 mean return with no episode that falls."""
    assert not (bundled_expert_dir(ENV) / "demos.npz").exists()
    recipe = bundled_recipe(ENV)
    assert recipe is not None and default_demos_problem(ENV) is None
    path = bundled_demos_path(ENV)
    assert path.is_relative_to(cache)
    demos = Demos.load(path)
    assert demos.n_episodes == recipe.episodes and demos.obs.shape[1:] == (348,)
    assert not demos.terminals.any() and np.all(np.diff(np.concatenate([[0], demos.episode_ends])) == 1000)
    assert demos.episode_returns().min() > 5000
    assert demos.meta["action_noise"] == recipe.action_noise and demos.meta["episode_seeds"][0] == recipe.seed


def test_default_demos_are_collected_once_and_again_for_another_recipe(
    tmp_path: Path, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assets = small_assets(tmp_path, monkeypatch, episodes=2)
    seen: list[tuple[int, int, int]] = []
    first = bundled_demos_path(ENV, progress=lambda *p: seen.append(p))
    assert [kept for kept, _, _ in seen][-1] == 2 and all(wanted == 2 for _, _, wanted in seen)
    assert Demos.load(first).n_episodes == 2
    stamp = first.stat().st_mtime_ns

    def no_collecting(*args: object, **kwargs: object) -> None:
        raise AssertionError("the cached file should have been used")

    monkeypatch.setattr(demos_module, "collect_demos", no_collecting)
    assert bundled_demos_path(ENV) == first and first.stat().st_mtime_ns == stamp
    # Another recipe is another file; the first stays as it was.
    recipe = assets / "humanoid-v5" / RECIPE_FILE
    recipe.write_text(recipe.read_text().replace("episodes = 2", "episodes = 3"))
    with pytest.raises(AssertionError, match="cached file"):
        bundled_demos_path(ENV)
    assert first.is_file() and first.stat().st_mtime_ns == stamp


def test_a_recipe_with_an_unknown_key_is_refused_by_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assets = small_assets(tmp_path, monkeypatch, episodes=2)
    recipe = assets / "humanoid-v5" / RECIPE_FILE
    recipe.write_text(recipe.read_text() + "episode_count = 3\n")
    with pytest.raises(ValueError, match=r"unknown keys \['episode_count'\]"):
        bundled_recipe(ENV)


def test_preflab_run_collects_the_demos_with_a_progress_bar_then_clones_them(
    tmp_path: Path, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    small_assets(tmp_path, monkeypatch, episodes=2)
    out = tmp_path / "run"
    args = ["run", "--env", ENV, "--until-round", "0", "--out", str(out)]
    args += ["--set", "bc_updates=5", "--set", "eval_episodes=1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "made at first use: 2 episodes of the bundled expert" in res.output
    assert "collecting Humanoid-v5 demos" in res.output
    assert "BC on 2000 demo transitions" in res.output
    assert (out / "metrics.csv").is_file()
    # The second run finds them in the cache: no collecting, no bar.
    res = runner.invoke(app, [*args[:-4], "--out", str(tmp_path / "run2"), *args[-4:]])
    assert res.exit_code == 0, res.output
    assert "collecting" not in res.output and "BC on 2000 demo transitions" in res.output


def test_an_env_without_default_demos_says_how_to_make_them(tmp_path: Path) -> None:
    res = runner.invoke(app, ["run", "--env", "Walker2d-v5", "--until-round", "0", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert "preflab demos collect" in res.output and "--demos FILE" in res.output
    assert not (tmp_path / "r").exists()
