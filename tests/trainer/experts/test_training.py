"""Training an expert (``trainer.experts.training``): what a finished run leaves (model,
statistics, provenance, train log), TD3, and signal handlers only while training."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np

from tests.trainer.experts.support import ENV, train, train_log
from trainer.demos import collect_demos
from trainer.experts import IdentityObsNormalizer, load_expert

# Read at import, before any fixture trains.
SIGINT_BEFORE, SIGTERM_BEFORE = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)


def test_train_expert_writes_a_loadable_expert_with_provenance(tiny_expert: Path) -> None:
    assert {p.name for p in tiny_expert.iterdir()} >= {"model.zip", "vecnormalize.pkl", "expert.json"}
    meta = json.loads((tiny_expert / "expert.json").read_text())
    assert meta["env_id"] == "Hopper-v5" and meta["seed"] == 3 and meta["timesteps"] == 512
    assert meta["eval"]["episodes"] == 2 and np.isfinite(meta["eval"]["mean_return"])
    assert meta["wall_time_s"] > 0 and meta["command"] == "test"
    model, vecnorm = load_expert(tiny_expert)
    assert model.observation_space.shape == (11,)
    assert vecnorm.training is False and vecnorm.norm_reward is False
    # The saved statistics are the trained ones, not a fresh normaliser.
    assert not np.allclose(vecnorm.obs_rms.mean, 0.0)


def test_td3_expert_trains_and_loads(tmp_path: Path) -> None:
    td3 = {"learning_starts": 50, "batch_size": 32, "buffer_size": 5000, "policy_kwargs": {"net_arch": [32, 32]}}
    result = train(ENV, tmp_path / "out", 200, algo="td3", checkpoint_dir=tmp_path / "ckpt", hyperparams=td3,
                   eval_every=100, eval_every_episodes=1, eval_episodes=1, final_model="last",
                   log=lambda s: None)  # fmt: skip
    assert result.algo == "td3" and result.timesteps == result.trained_timesteps == 200
    meta = json.loads((tmp_path / "out" / "expert.json").read_text())
    assert meta["algo"] == "td3" and meta["selection"]["rule"] == "last"
    assert meta["hyperparams"]["action_noise_std"] == 0.1 and meta["hyperparams"]["policy_delay"] == 2
    model, normalizer = load_expert(tmp_path / "out")
    assert type(model).__name__ == "TD3" and isinstance(normalizer, IdentityObsNormalizer)
    assert len(collect_demos(tmp_path / "out", n_episodes=1, command="t").obs) > 0


def test_signals_are_handled_only_while_training(sac_run: Path) -> None:
    """SIGINT/SIGTERM handlers are put back once training returns (to what the process had:
    Python's default, or SIG_IGN in a job started in the background)."""
    assert signal.getsignal(signal.SIGINT) is SIGINT_BEFORE and signal.getsignal(signal.SIGTERM) is SIGTERM_BEFORE
    meta = json.loads((sac_run / "out" / "expert.json").read_text())
    assert meta["algo"] == "sac" and meta["timesteps"] in (150, 300)
    assert [int(r["steps"]) for r in train_log(sac_run / "out")] == [150, 300]
