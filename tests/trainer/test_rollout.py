import numpy as np
import pytest

from trainer.envs import TRAINING_HORIZON, evaluation_env, training_env
from trainer.rollout import collect_segments, evaluate


def test_segments_have_the_clip_length_and_their_metadata(scripted_policy):
    segs = collect_segments(scripted_policy, "Hopper-v5", 7, seed=5, meta={"round": 2, "checkpoint": "round_001"})
    assert len(segs) == 7
    assert all(s.n_steps == 188 and s.obs.shape == (188, 11) and s.actions.shape == (188, 3) for s in segs)
    assert all(s.qpos.shape == (188, 6) and s.qvel.shape == (188, 6) for s in segs)
    meta = segs[0].meta
    assert meta["round"] == 2 and meta["checkpoint"] == "round_001" and meta["seed"] == 5
    assert {"episode", "start_step", "episode_seed"} <= set(meta)
    # A training episode (400 steps) holds two consecutive 188-step segments.
    assert TRAINING_HORIZON == 400
    assert [s.meta["episode"] for s in segs] == [0, 0, 1, 1, 2, 2, 3]
    assert segs[1].meta["start_step"] - segs[0].meta["start_step"] == 188
    assert all(0 <= s.meta["start_step"] <= 400 - 2 * 188 for s in segs[::2])


def test_segment_state_is_before_each_step_and_rewards_are_the_envs(scripted_policy):
    seg = collect_segments(scripted_policy, "Hopper-v5", 1, seed=0)[0]
    env = training_env("Hopper-v5")
    env.reset(seed=0)
    for k in (0, 50, 187):
        env.unwrapped.set_state(seg.qpos[k], seg.qvel[k])
        np.testing.assert_allclose(env.unwrapped._get_obs(), seg.obs[k], atol=1e-5)
        obs, reward, *_ = env.step(seg.actions[k])
        assert reward == pytest.approx(seg.true_rewards[k], abs=1e-4)
        if k + 1 < seg.n_steps:
            np.testing.assert_allclose(obs, seg.obs[k + 1], atol=1e-5)


def test_segments_are_reproducible_from_the_seed(scripted_policy):
    a = collect_segments(scripted_policy, "Hopper-v5", 2, seed=11)
    b = collect_segments(scripted_policy, "Hopper-v5", 2, seed=11)
    c = collect_segments(scripted_policy, "Hopper-v5", 2, seed=12)
    np.testing.assert_array_equal(a[1].obs, b[1].obs)
    assert not np.array_equal(a[0].obs, c[0].obs)


def test_evaluate_uses_the_true_env_with_termination():
    zero = lambda obs: np.zeros((len(obs), 3), dtype=np.float32)  # noqa: E731
    mean, std = evaluate(zero, "Hopper-v5", n_episodes=3, seed=4)
    expected = []
    for k in range(3):
        env = evaluation_env("Hopper-v5")
        env.reset(seed=4 + k)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(np.zeros(3))
            total += r
            done = terminated or truncated
        expected.append(total)
    assert mean == pytest.approx(np.mean(expected))
    assert std == pytest.approx(np.std(expected))


def test_random_policy_falls_fast_on_the_true_env():
    rng = np.random.default_rng(0)
    rand = lambda obs: rng.uniform(-1, 1, size=(len(obs), 3))  # noqa: E731
    mean, _ = evaluate(rand, "Hopper-v5", n_episodes=5, seed=0)
    assert mean < 100  # ~30 steps of ~1 reward each; a full episode would be ~1000


def _stand_still(obs: np.ndarray) -> np.ndarray:
    """No torque: Hopper topples after ~150 steps, inside its first 188-step segment."""
    return np.zeros((len(obs), 3), dtype=np.float32)


def test_skip_fallen_starts_no_segment_after_the_fall():
    kept = collect_segments(_stand_still, "Hopper-v5", 4, seed=3)
    # Without the option, the second segment of each 400-step episode is a body lying
    # still after the fall: the training env pays it exactly 0, so its pairs are ties.
    assert [s.meta["episode"] for s in kept] == [0, 0, 1, 1]
    assert all(np.all(s.true_rewards == 0.0) for s in kept[1::2])
    skipped = collect_segments(_stand_still, "Hopper-v5", 4, seed=3, skip_fallen=True)
    assert [s.meta["episode"] for s in skipped] == [0, 1, 2, 3]
    for seg in skipped:
        # Each holds the fall: alive (paid) steps first, then the absorbed zeros.
        assert seg.true_rewards[0] > 0 and seg.true_rewards[-1] == 0.0
    # The same episode seeds give the same first segment either way.
    np.testing.assert_array_equal(skipped[0].obs, kept[0].obs)
    np.testing.assert_array_equal(skipped[1].obs, kept[2].obs)


def test_skip_fallen_changes_nothing_for_a_policy_that_stays_up():
    from trainer.experts import bundled_expert_dir, load_expert

    model, normalizer = load_expert(bundled_expert_dir("Hopper-v5"))
    kw = dict(seed=8, obs_normalizer=normalizer, deterministic=True)
    a = collect_segments(model, "Hopper-v5", 4, **kw)
    b = collect_segments(model, "Hopper-v5", 4, skip_fallen=True, **kw)
    assert [s.meta["episode"] for s in a] == [s.meta["episode"] for s in b] == [0, 0, 1, 1]
    assert all(s.true_rewards.min() > 0 for s in a)  # the expert hops through both segments
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.obs, y.obs)
