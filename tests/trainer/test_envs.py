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
    # After the fall the healthy bonus stops: the true reward still says "fallen".
    assert infos[-1]["reward_survive"] == 0.0


def test_env_without_termination_flag_is_wrapped():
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
