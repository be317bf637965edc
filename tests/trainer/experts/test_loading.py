"""Loading an expert (``trainer.experts.loading``): the bundled experts (and their demos)
still perform, missing ones say how to make them, and an older expert.json loads."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.experts.support import ENV, flat
from trainer.demos import bundled_demos_path
from trainer.experts import bundled_expert_dir, evaluate_expert, load_expert
from trainer.types import Demos

runner = CliRunner()


def test_bundled_hopper_expert_and_demos_are_good() -> None:
    expert_dir = bundled_expert_dir("Hopper-v5")
    meta = json.loads((expert_dir / "expert.json").read_text())
    assert meta["eval"]["mean_return"] > 2500, meta["eval"]
    demos = Demos.load(bundled_demos_path("Hopper-v5"))
    assert demos.n_episodes == 10 and demos.obs.shape[1] == 11 and demos.meta["source"] == "expert"
    assert demos.episode_returns().mean() > 2500
    # The shipped expert still performs in this install (model, stats and env agree).
    returns, _ = evaluate_expert(expert_dir, n_episodes=1)
    assert returns[0] > 2000
    total = sum(p.stat().st_size for p in expert_dir.rglob("*") if p.is_file())
    assert total < 8_000_000, "bundled files should stay small (no checkpoints)"


def test_bundled_humanoid_expert_walks_a_whole_episode() -> None:
    """The Humanoid-v5 SAC expert preflab trained itself (450k steps, 188 min on one core;
    docs/trainer.md): above issue 7's 5,000, and it walks the whole 1,000-step episode.
    Its demos are made from it at first use (tests/trainer/test_default_demos.py)."""
    expert_dir = bundled_expert_dir("Humanoid-v5")
    meta = json.loads((expert_dir / "expert.json").read_text())
    assert meta["algo"] == "sac" and meta["eval"]["mean_return"] > 5000, meta["eval"]
    returns, lengths = evaluate_expert(expert_dir, n_episodes=1)
    assert returns[0] > 4000 and lengths[0] == 1000  # random actions: ~120 in ~25 steps
    total = sum(p.stat().st_size for p in expert_dir.rglob("*") if p.is_file())
    # model.zip (7.1 MB, optimiser states kept so training can continue): a checkpoint,
    # a replay buffer or a demo file more would pass this.
    assert total < 9_000_000, "bundled files should stay small (no checkpoints, replay buffers or demo files)"


def test_no_bundled_files_for_other_envs_says_how_to_make_them() -> None:
    with pytest.raises(FileNotFoundError, match="preflab expert train --env Walker2d-v5"):
        bundled_expert_dir("Walker2d-v5")
    with pytest.raises(FileNotFoundError, match="preflab demos collect"):
        bundled_demos_path("Walker2d-v5")


def test_an_expert_json_without_algo_loads_as_ppo(tmp_path: Path) -> None:
    """The bundled Hopper expert's format (PPO + vecnormalize.pkl) keeps working without the new fields."""
    src = bundled_expert_dir(ENV)
    dst = tmp_path / "hopper"
    shutil.copytree(src, dst)
    meta = json.loads((dst / "expert.json").read_text())
    for key in ("algo", "normalize_obs"):
        meta.pop(key, None)
    (dst / "expert.json").write_text(json.dumps(meta))
    model, vecnorm = load_expert(dst)
    assert type(model).__name__ == "PPO" and vecnorm.training is False and not np.allclose(vecnorm.obs_rms.mean, 0)
    returns, _ = evaluate_expert(dst, n_episodes=1)
    assert returns[0] > 2000
    (dst / "vecnormalize.pkl").unlink()
    res = runner.invoke(app, ["expert", "eval", "--expert", str(dst)])
    assert res.exit_code == 2 and "vecnormalize.pkl is missing" in flat(res.output)


def test_cli_eval_of_a_directory_without_an_expert_exits_2(tmp_path: Path) -> None:
    res = runner.invoke(app, ["expert", "eval", "--expert", str(tmp_path)])
    assert res.exit_code == 2 and "not an expert directory" in flat(res.output)
