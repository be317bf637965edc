"""Shared fixtures for the trainer tests: tiny demos from a known scripted policy,
synthetic segments whose true reward is a known function, and a tiny trained expert."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from tests.trainer.experts.support import TINY_PPO, train
from trainer.envs import training_env
from trainer.types import Demos, Segment

HOPPER = "Hopper-v5"


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def linear_policy(seed: int = 0, scale: float = 0.3) -> Callable[[np.ndarray], np.ndarray]:
    """A fixed random linear controller on Hopper: obs (N, 11) → actions (N, 3) in [-1, 1]."""
    w = np.random.default_rng(seed).normal(size=(3, 11)) * scale
    return lambda obs: np.clip(np.asarray(obs) @ w.T, -1.0, 1.0).astype(np.float32)


def record_demos(policy: Callable[[np.ndarray], np.ndarray], episodes: int = 3, horizon: int = 200) -> Demos:
    """Run ``policy`` on the fixed-horizon Hopper and keep the transitions as demos."""
    env = training_env(HOPPER, horizon=horizon)
    obs_l, act_l, rew_l, term_l, ends = [], [], [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        done = False
        while not done:
            action = policy(obs[None])[0]
            obs_l.append(obs)
            act_l.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            rew_l.append(reward)
            term_l.append(terminated)
            done = terminated or truncated
        ends.append(len(obs_l))
    env.close()
    return Demos(
        obs=np.asarray(obs_l, dtype=np.float32),
        actions=np.asarray(act_l, dtype=np.float32),
        rewards=np.asarray(rew_l, dtype=np.float32),
        terminals=np.asarray(term_l, dtype=bool),
        episode_ends=np.asarray(ends),
        meta={"env_id": HOPPER, "source": "scripted linear policy (tests)"},
    )


@pytest.fixture(scope="session")
def scripted_policy() -> Callable[[np.ndarray], np.ndarray]:
    return linear_policy()


@pytest.fixture(scope="session")
def scripted_demos(scripted_policy) -> Demos:
    return record_demos(scripted_policy)


@pytest.fixture(scope="session")
def demos_file(scripted_demos, tmp_path_factory) -> Path:
    return scripted_demos.save(tmp_path_factory.mktemp("demos") / "demos.npz")


def true_reward_fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The known reward of the synthetic segments."""
    return obs[:, 0] - 0.5 * obs[:, 1] ** 2 + 0.3 * actions[:, 0]


def synthetic_segments(n: int, *, seed: int, steps: int = 20, obs_dim: int = 4, act_dim: int = 2) -> list[Segment]:
    """Segments of Gaussian obs/actions around a per-segment offset, rewarded by ``true_reward_fn``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        centre = rng.normal(size=obs_dim)
        obs = (centre + 0.5 * rng.normal(size=(steps, obs_dim))).astype(np.float32)
        actions = rng.uniform(-1, 1, size=(steps, act_dim)).astype(np.float32)
        out.append(
            Segment(
                obs=obs,
                actions=actions,
                true_rewards=true_reward_fn(obs, actions).astype(np.float32),
                qpos=np.zeros((steps, 1)),
                qvel=np.zeros((steps, 1)),
                env_id="synthetic",
                meta={"i": i},
            )
        )
    return out


@pytest.fixture(scope="session")
def make_segments() -> Callable[..., list[Segment]]:
    """``make_segments(n, seed=...)``: synthetic segments rewarded by ``true_reward_fn``."""
    return synthetic_segments


@pytest.fixture(scope="session")
def make_demos() -> Callable[..., Demos]:
    """``make_demos(policy, episodes=3, horizon=200)``: record demos of a policy on Hopper."""
    return record_demos


@pytest.fixture(scope="module")
def tiny_expert(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 512-step PPO expert on Hopper (its checkpoints beside it, in ``../ckpt``)."""
    root = tmp_path_factory.mktemp("expert")
    out = root / "out"
    train(
        "Hopper-v5", out, 512, seed=3, checkpoint_dir=root / "ckpt", checkpoint_every=256,
        hyperparams=TINY_PPO, eval_episodes=2, log=lambda s: None, command="test",
    )  # fmt: skip
    return out
