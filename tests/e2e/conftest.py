"""Fixtures for the end-to-end tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory) -> Path:
    """Two short Hopper episodes of a fixed, hand-written gait (enough to exercise BC)."""
    import gymnasium as gym

    from trainer.types import Demos

    env = gym.make("Hopper-v5")
    obs_l, act_l, rew_l, term_l, ends = [], [], [], [], []
    for ep in range(2):
        obs, _ = env.reset(seed=ep)
        for t in range(120):
            action = np.clip(np.sin(0.2 * t + np.arange(3)), -1, 1).astype(np.float32)
            nxt, r, term, trunc, _ = env.step(action)
            obs_l.append(obs), act_l.append(action), rew_l.append(r), term_l.append(term)
            obs = nxt
            if term or trunc:
                break
        ends.append(len(obs_l))
    env.close()
    demos = Demos(
        obs=np.array(obs_l, dtype=np.float32),
        actions=np.array(act_l, dtype=np.float32),
        rewards=np.array(rew_l, dtype=np.float32),
        terminals=np.array(term_l),
        episode_ends=np.array(ends),
        meta={"env_id": "Hopper-v5", "source": "test gait"},
    )
    return demos.save(tmp_path_factory.mktemp("demos") / "demos.npz")


