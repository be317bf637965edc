import numpy as np
import pytest

from trainer.envs import IgnoreTermination, get_state, make_env, segment_steps


def _run_random(env, seed: int = 0) -> tuple[int, list[dict]]:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    steps, infos, done = 0, [], False
    while not done:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        infos.append(info)
        steps += 1
        done = terminated or truncated
    return steps, infos


def test_segment_steps_are_one_and_a_half_seconds():
    assert segment_steps("Hopper-v5") == 188
    assert segment_steps("Humanoid-v5") == 100
    assert segment_steps("Hopper-v5", seconds=1.0) == 125


def test_true_hopper_ends_early_but_training_hopper_runs_the_whole_horizon():
    true_steps, _ = _run_random(make_env("Hopper-v5", terminate_when_unhealthy=True))
    fixed_steps, infos = _run_random(make_env("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=300))
    assert true_steps < 188  # a random Hopper falls before one segment is over
    assert fixed_steps == 300
    assert infos[-1]["env_terminated"] and infos[-1]["reward_survive"] == 0.0  # it fell and kept going


def test_a_fallen_hopper_earns_nothing_while_termination_is_off():
    """Sliding forward on the ground must not pay: the true env would have ended there."""
    env = make_env("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=200)
    raw = make_env("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=200, fallen_reward=None)
    for e in (env, raw):
        e.reset(seed=1)
    rewards, raw_rewards, fallen = [], [], []
    for _ in range(200):
        action = np.array([1.0, -1.0, 1.0], dtype=np.float32)
        _, r, _, _, info = env.step(action)
        _, r_raw, _, _, _ = raw.step(action)
        rewards.append(r)
        raw_rewards.append(r_raw)
        fallen.append(bool(info.get("env_terminated")))
    fallen = np.array(fallen)
    assert fallen.any() and (~fallen).any()
    assert np.all(np.array(rewards)[fallen] == 0.0)
    np.testing.assert_allclose(np.array(rewards)[~fallen], np.array(raw_rewards)[~fallen])
    assert np.any(np.array(raw_rewards)[fallen] != 0.0)  # the env itself would have paid


def test_any_env_can_run_without_termination():
    env = make_env("InvertedPendulum-v5", terminate_when_unhealthy=False, max_episode_steps=100)
    assert isinstance(env, IgnoreTermination)
    steps, infos = _run_random(env)
    assert steps == 100
    assert any(i.get("env_terminated") for i in infos)  # it did fall, and kept going


def test_get_state_is_the_state_before_the_step():
    env = make_env("Hopper-v5", terminate_when_unhealthy=False, seed=3)
    qpos, qvel = get_state(env)
    action = np.full(3, 0.5, dtype=np.float32)
    obs1, *_ = env.step(action)
    assert not np.allclose(get_state(env)[0], qpos)
    env.unwrapped.set_state(qpos, qvel)
    obs2, *_ = env.step(action)
    np.testing.assert_allclose(obs1, obs2, atol=1e-10)


def test_unknown_env_says_what_to_use():
    with pytest.raises(ValueError, match="Hopper-v5"):
        make_env("Hoper-v5", terminate_when_unhealthy=True)
