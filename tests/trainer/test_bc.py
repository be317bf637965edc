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


def _noisy_demos(scripted_demos, scale: float = 0.6):
    """The scripted demos with label noise on the actions: a net big enough memorises it,
    so its loss on other episodes first falls, then rises."""
    from trainer.types import Demos

    rng = np.random.default_rng(4)
    noisy = scripted_demos.actions + scale * rng.standard_normal(scripted_demos.actions.shape).astype(np.float32)
    return Demos(scripted_demos.obs, noisy, scripted_demos.rewards, scripted_demos.terminals,
                 scripted_demos.episode_ends, meta=dict(scripted_demos.meta))  # fmt: skip


def test_early_stopping_keeps_the_weights_with_the_lowest_held_out_loss(scripted_demos):
    from trainer.bc import held_out_episodes, train_bc
    from trainer.ppo import mean_actions, new_bundle

    demos = _noisy_demos(scripted_demos)
    mask = held_out_episodes(demos, 0.25, seed=0)
    # Whole episodes are held out, at least one, never all.
    held = [bool(mask[ep.start]) for ep in demos.episodes()]
    assert 1 <= sum(held) < len(held)
    assert all(mask[ep.start : ep.stop].all() == h for ep, h in zip(demos.episodes(), held))

    def fit(patience: int):
        bundle = new_bundle("Hopper-v5", seed=1)
        obs = bundle.vecnorm.normalize_obs(demos.obs)
        cfg = BCConfig(n_updates=600, batch_size=256, lr=3e-3, patience=patience)
        report = train_bc(bundle.model.policy, obs, demos.actions, config=cfg, rng=np.random.default_rng(0),
                          val_mask=mask)  # fmt: skip
        with torch.no_grad():
            o = torch.as_tensor(obs[mask], dtype=torch.float32)
            a = torch.as_tensor(demos.actions[mask])
            val_now = float(torch.nn.functional.mse_loss(mean_actions(bundle.model.policy, o), a))
        bundle.close()
        return report, val_now

    full, full_val = fit(patience=0)
    losses = [r["val_loss"] for r in full.rows]
    assert full.rows[-1]["updates"] >= 600 and not full.best
    assert full_val > min(losses) * 1.05  # trained to the end, it overfits the noise
    early, early_val = fit(patience=60)
    assert early.rows[-1]["updates"] < 600  # it stopped
    assert early.best["val_loss"] == min(r["val_loss"] for r in early.rows)
    assert early_val == pytest.approx(early.best["val_loss"], rel=1e-5)  # the best weights are the ones kept
    assert early_val < full_val


def test_clone_holds_out_episodes_from_its_settings(scripted_demos, tmp_path):
    demos = _noisy_demos(scripted_demos)
    cfg = BCConfig(n_updates=300, batch_size=256, lr=3e-3, val_episode_fraction=0.25, patience=50)
    bundle, report = clone(demos, "Hopper-v5", tmp_path / "p", seed=0, config=cfg)
    per_episode = len(demos.obs) // demos.n_episodes
    assert report.n_val > 0 and report.n_val % per_episode == 0 and report.n_train + report.n_val == len(demos.obs)
    info = json.loads((tmp_path / "p" / "bc.json").read_text())
    assert info["kept"]["updates"] == report.best["updates"]
    bundle.close()
    one = demos.take_episodes(np.array([0]))
    with pytest.raises(ValueError, match="at least 2 episodes"):
        clone(one, "Hopper-v5", seed=0, config=cfg)
