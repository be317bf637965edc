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
    """After the step the true env would have ended on, nothing pays, up to the horizon."""
    env = make_env("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=200)
    raw = make_env("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=200, fallen_reward=None)
    true = make_env("Hopper-v5", terminate_when_unhealthy=True, max_episode_steps=200)
    for e in (env, raw, true):
        e.reset(seed=1)
    action = np.array([1.0, -1.0, 1.0], dtype=np.float32)
    rewards, raw_rewards, ended = [], [], []
    for _ in range(200):
        _, r, _, _, info = env.step(action)
        rewards.append(r)
        raw_rewards.append(raw.step(action)[1])
        ended.append(bool(info.get("env_terminated")))
    true_return, done = 0.0, False
    while not done:
        _, r, terminated, truncated, _ = true.step(action)
        true_return += r
        done = terminated or truncated
    first = ended.index(True)
    assert all(ended[first:]) and not any(ended[:first])  # absorbed until the episode ends
    assert np.all(np.array(rewards[first:]) == 0.0)
    assert np.any(np.array(raw_rewards[first:]) != 0.0)  # the env itself would have paid
    # The no-termination return is the true env's return, minus the last (falling) step.
    assert sum(rewards) == pytest.approx(true_return - raw_rewards[first], rel=1e-6)
    env.reset(seed=2)
    assert "env_terminated" not in env.step(np.zeros(3, dtype=np.float32))[4]  # reset clears it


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
