import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

from trainer.bc import BCConfig, clone
from trainer.envs import training_env
from trainer.ppo import (
    LearnedRewardVecEnv,
    PPOConfig,
    actor_parameters,
    finetune,
    make_vec_env,
    mean_actions,
    new_bundle,
    value_parameters,
)
from trainer.reward_model import RewardModel, RewardModelConfig

SMALL = PPOConfig(n_envs=2, n_steps=256, batch_size=128, n_epochs=2)  # 512 steps per update


def _action_reward(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    return actions.sum(axis=1) * 10.0


def test_wrapper_hands_out_the_learned_reward_and_keeps_the_true_one():
    horizon = 40
    venv = LearnedRewardVecEnv(DummyVecEnv([lambda: training_env("Hopper-v5", horizon=horizon)] * 2), _action_reward)
    venv.seed(7)
    venv.reset()
    reference = training_env("Hopper-v5", horizon=horizon)
    reference.reset(seed=7)  # DummyVecEnv seeds env i with seed + i
    rng = np.random.default_rng(0)
    true_total, episode_returns = 0.0, []
    for t in range(horizon):
        actions = rng.uniform(-1, 1, size=(2, 3)).astype(np.float32)
        _, rewards, dones, infos = venv.step(actions)
        np.testing.assert_allclose(rewards, _action_reward(None, actions), rtol=1e-6)
        _, true_r, *_ = reference.step(actions[0])
        assert infos[0]["true_reward"] == pytest.approx(true_r)
        true_total += true_r
        if dones[0]:
            episode_returns.append(infos[0]["true_episode_return"])
    assert dones.all() and t == horizon - 1
    assert episode_returns == [pytest.approx(true_total)]
    assert len(venv.true_episode_returns) == 2


def test_wrapper_scores_the_observation_the_action_was_taken_in():
    seen = []

    def record(obs, actions):
        seen.append(obs.copy())
        return np.zeros(len(obs))

    venv = LearnedRewardVecEnv(DummyVecEnv([lambda: training_env("Hopper-v5", horizon=5)]), record)
    first = venv.reset()
    second, *_ = venv.step(np.zeros((1, 3), dtype=np.float32))
    venv.step(np.zeros((1, 3), dtype=np.float32))
    np.testing.assert_array_equal(seen[0], first)
    np.testing.assert_array_equal(seen[1], second)


def test_fallen_reward_replaces_the_learned_reward_once_the_env_would_have_ended():
    """A hopper driven by full-torque actions tips over within ~100 steps; from that step
    on (the true env would have ended the episode there) PPO sees the fallen reward, not
    the reward model's, and the true reward of those steps is 0."""

    def always_five(obs, actions):
        return np.full(len(obs), 5.0)

    runs = {}
    for fallen in (None, -3.0):
        venv = make_vec_env("Hopper-v5", n_envs=1, seed=3, reward_fn=always_five, horizon=200, fallen_reward=fallen)
        venv.reset()
        seen, true = [], []
        for _ in range(200):
            _, rewards, _, infos = venv.step(np.ones((1, 3), dtype=np.float32))
            seen.append(float(rewards[0]))
            true.append(infos[0]["true_reward"])
        runs[fallen] = (np.array(seen), np.array(true))
        venv.close()
    seen, true = runs[-3.0]
    first = int(np.argmax(seen == -3.0))
    assert 0 < first < 200, "the hopper should fall within the 200 steps"
    assert (seen[:first] == 5.0).all() and (seen[first:] == -3.0).all()
    assert (true[first:] == 0.0).all() and (true[:first] != 0.0).all()
    # Without a fallen reward the learned reward is paid throughout (the same episode).
    assert (runs[None][0] == 5.0).all()
    np.testing.assert_array_equal(runs[None][1], true)


@pytest.fixture(scope="module")
def bc_dir(scripted_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo") / "bc"
    bundle, _ = clone(scripted_demos, "Hopper-v5", out, seed=0, config=BCConfig(n_updates=100), ppo_config=SMALL)
    bundle.close()
    return out


def _reward_model() -> RewardModel:
    return RewardModel(RewardModelConfig(obs_dim=11, act_dim=3), seed=0)


def test_value_warmup_leaves_the_actor_unchanged(bc_dir):
    bundle = finetune(bc_dir, _reward_model(), "Hopper-v5", 1024, value_warmup_timesteps=1024, config=SMALL)
    from trainer.ppo import load_bundle

    original = load_bundle(bc_dir, "Hopper-v5", seed=0)
    for a, b in zip(actor_parameters(original.model.policy), actor_parameters(bundle.model.policy)):
        assert torch.equal(a, b)
    changed = [not torch.equal(a, b) for a, b in zip(value_parameters(original.model.policy), value_parameters(bundle.model.policy))]
    assert all(changed)
    assert bundle.model.num_timesteps == 1024
    # After the warm-up, PPO does update the actor.
    bundle = finetune(bundle, _reward_model(), "Hopper-v5", 512, value_warmup_timesteps=0)
    assert any(not torch.equal(a, b) for a, b in zip(actor_parameters(original.model.policy), actor_parameters(bundle.model.policy)))
    assert bundle.model.num_timesteps == 1536
    bundle.close()
    original.close()


def test_bc_term_pulls_the_actor_towards_the_demos(scripted_demos):
    bundle = new_bundle("Hopper-v5", seed=0, config=SMALL)
    obs = bundle.vecnorm.normalize_obs(scripted_demos.obs)
    model = bundle.model.configure(
        bc_obs=obs, bc_actions=scripted_demos.actions, bc_coef=10.0, bc_decay_timesteps=10_000, bc_steps=20
    )

    def bc_loss() -> float:
        with torch.no_grad():
            pred = mean_actions(model.policy, torch.as_tensor(obs))
            return float(torch.nn.functional.mse_loss(pred, torch.as_tensor(scripted_demos.actions)))

    model.num_timesteps = 0
    assert model.bc_weight() == pytest.approx(10.0)
    before = bc_loss()
    for _ in range(5):
        model._bc_regularise()
    assert bc_loss() < 0.5 * before
    model.num_timesteps = 5_000
    assert model.bc_weight() == pytest.approx(5.0)
    model.num_timesteps = 20_000
    assert model.bc_weight() == 0.0
    bundle.close()


def test_finetune_saves_the_bundle(bc_dir, tmp_path):
    out = tmp_path / "round1"
    bundle = finetune(bc_dir, None, "Hopper-v5", 512, value_warmup_timesteps=0, config=SMALL, out_dir=out)
    assert (out / "policy.zip").exists() and (out / "vecnormalize.pkl").exists()
    from trainer.ppo import load_bundle

    again, before = load_bundle(out, "Hopper-v5", seed=0), load_bundle(bc_dir, "Hopper-v5", seed=0)
    assert again.model.num_timesteps == 512
    obs = np.random.default_rng(0).normal(size=(20, 11)).astype(np.float32)
    a_new, _ = again.model.predict(again.vecnorm.normalize_obs(obs), deterministic=True)
    a_bc, _ = before.model.predict(before.vecnorm.normalize_obs(obs), deterministic=True)
    assert not np.allclose(a_new, a_bc)  # the saved policy is the fine-tuned one
    for b in (bundle, again, before):
        b.close()


def test_load_of_a_missing_policy_dir_says_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="trainer.bc.clone"):
        finetune(tmp_path, None, "Hopper-v5", 10)
