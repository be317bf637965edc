import csv
import json

import numpy as np
import pytest
import torch

from trainer.bc import BCConfig, clone, obs_stats
from trainer.demos import slice_demos
from trainer.ppo import load_bundle, value_parameters
from trainer.rollout import as_policy_fn, collect_segments


@pytest.fixture(scope="module")
def cloned(scripted_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "policy"
    bundle, report = clone(scripted_demos, "Hopper-v5", out, seed=0, config=BCConfig(n_updates=300))
    return bundle, report, out


def test_clone_reproduces_the_demonstrators_actions(cloned, scripted_policy):
    bundle, report, _ = cloned
    assert report.train_loss < 0.01
    act = as_policy_fn(bundle.model, bundle.vecnorm, deterministic=True)
    # States the demonstrator visits on fresh episodes (not the training transitions).
    fresh = collect_segments(scripted_policy, "Hopper-v5", 2, seed=123, seg_len=60, horizon=200)
    obs = np.concatenate([s.obs for s in fresh])
    demo_actions = np.concatenate([s.actions for s in fresh])
    err = np.abs(act(obs) - demo_actions).mean()
    assert err < 0.1  # actions span [-1, 1]; a random policy would be ~0.7 off


def test_clone_writes_a_policy_dir_with_frozen_demo_normalisation(cloned, scripted_demos):
    bundle, report, out = cloned
    for name in ("policy.zip", "vecnormalize.pkl", "bc_loss.csv", "bc.json"):
        assert (out / name).exists(), name
    with (out / "bc_loss.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["train_loss"]) < 0.1 * float(rows[0]["train_loss"])
    info = json.loads((out / "bc.json").read_text())
    assert info["n_transitions"] == len(scripted_demos.obs)
    mean, var = obs_stats(scripted_demos.obs)
    loaded = load_bundle(out, "Hopper-v5", seed=0)
    assert loaded.vecnorm.training is False and loaded.vecnorm.norm_reward is False
    np.testing.assert_allclose(loaded.vecnorm.obs_rms.mean, mean, rtol=1e-6)
    np.testing.assert_allclose(loaded.vecnorm.obs_rms.var, var, rtol=1e-6)
    a1 = as_policy_fn(bundle.model, bundle.vecnorm)(scripted_demos.obs[:50])
    a2 = as_policy_fn(loaded.model, loaded.vecnorm)(scripted_demos.obs[:50])
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    loaded.close()


def test_log_std_is_set_low_after_cloning(cloned):
    bundle, _, _ = cloned
    np.testing.assert_allclose(bundle.model.policy.log_std.detach().numpy(), -1.0)


def test_bc_leaves_the_critic_alone(scripted_demos):
    from trainer.bc import train_bc
    from trainer.ppo import new_bundle

    bundle = new_bundle("Hopper-v5", seed=1)
    before = [p.detach().clone() for p in value_parameters(bundle.model.policy)]
    obs = bundle.vecnorm.normalize_obs(scripted_demos.obs)
    train_bc(bundle.model.policy, obs, scripted_demos.actions, config=BCConfig(n_updates=20), rng=np.random.default_rng(0))
    for b, p in zip(before, value_parameters(bundle.model.policy)):
        assert torch.equal(b, p)
    bundle.close()


def test_clone_works_from_five_sixty_step_windows(scripted_demos):
    few = slice_demos(scripted_demos, 5, 60, seed=0)
    assert len(few.obs) == 300
    bundle, report = clone(few, "Hopper-v5", seed=0, config=BCConfig(n_updates=300, val_fraction=0.2))
    assert report.n_train == 240 and report.n_val == 60
    assert report.train_loss < 0.01
    assert np.isfinite(report.val_loss)
    bundle.close()


def test_clone_refuses_demos_of_another_env(scripted_demos):
    from trainer.types import Demos

    other = Demos(
        scripted_demos.obs, scripted_demos.actions, scripted_demos.rewards, scripted_demos.terminals,
        scripted_demos.episode_ends, meta={"env_id": "Walker2d-v5"},
    )
    with pytest.raises(ValueError, match="Walker2d-v5"):
        clone(other, "Hopper-v5")


def test_scaled_exploration_std_follows_each_actions_range():
    from gymnasium.spaces import Box

    from trainer.bc import BCConfig, exploration_log_std

    hopper = Box(-1.0, 1.0, (3,), np.float32)
    np.testing.assert_allclose(exploration_log_std(hopper, BCConfig(log_std_scaled=True)), [-1.0] * 3)
    mixed = Box(np.array([-0.4, -2.0], np.float32), np.array([0.4, 2.0], np.float32))
    np.testing.assert_allclose(np.exp(exploration_log_std(mixed, BCConfig(log_std_scaled=True))), np.exp(-1.0) * np.array([0.4, 2.0]), rtol=1e-6)
    np.testing.assert_allclose(exploration_log_std(mixed, BCConfig()), [-1.0, -1.0])
    with pytest.raises(ValueError, match="bounded action space"):
        exploration_log_std(Box(-np.inf, np.inf, (2,), np.float32), BCConfig(log_std_scaled=True))
