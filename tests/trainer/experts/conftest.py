"""Fixtures of the expert tests: a finished tiny SAC run (the PPO one, ``tiny_expert``, is
in tests/trainer/conftest.py: the demo tests use it too)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.trainer.experts.support import ENV, TINY_SAC, train


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 300-step SAC run: its dir holds out/ and ckpt/."""
    root = tmp_path_factory.mktemp("sac")
    train(
        ENV, root / "out", 300, seed=0, algo="sac", checkpoint_dir=root / "ckpt", checkpoint_every=1000,
        hyperparams=TINY_SAC, eval_every=150, eval_every_episodes=1, eval_episodes=1, log=lambda s: None, command="t",
    )  # fmt: skip
    return root
