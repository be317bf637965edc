"""Gymnasium MuJoCo environments as the trainer uses them.

Termination is a setting here, not a fixed property of the env, because the moment an
episode ends tells the agent something about the task: a random Hopper falls and its
episode ends after ~30 steps, before a single 1.5 s segment is complete, and an agent
trained on a zero-mean learned reward learns to die or to survive from the episode end
alone. Preference training therefore uses a fixed horizon with termination off
(``training_env``), and evaluation uses the true env with its own termination
(``evaluation_env``). See docs/trainer.md.
"""

from __future__ import annotations

import inspect
from functools import lru_cache
from typing import Any

import gymnasium as gym
import numpy as np

# The horizon of preference training: every episode runs exactly this long, so that
# episode length carries no task information. 1000 is the v5 envs' own time limit.
TRAINING_HORIZON = 1000
SEGMENT_SECONDS = 1.5


class IgnoreTermination(gym.Wrapper):
    """Turns ``terminated`` into ``False`` for envs whose constructor has no switch for it.

    The physics simply continues; the time limit (``TimeLimit``) still truncates.
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            info["env_terminated"] = True
        return obs, reward, False, truncated, info


def _accepts_termination_kwarg(env_id: str) -> bool:
    spec = gym.spec(env_id)
    entry = spec.entry_point
    if isinstance(entry, str):
        module_name, _, attr = entry.partition(":")
        module = __import__(module_name, fromlist=[attr])
        entry = getattr(module, attr)
    try:
        return "terminate_when_unhealthy" in inspect.signature(entry).parameters
    except (TypeError, ValueError):
        return False


def make_env(
    env_id: str,
    *,
    terminate_when_unhealthy: bool,
    max_episode_steps: int | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    **env_kwargs: Any,
) -> gym.Env:
    """Build ``env_id`` with termination on or off and an optional horizon.

    :param terminate_when_unhealthy: False keeps the episode running after the agent
        falls (the true reward still drops: v5 envs pay the healthy bonus only while
        healthy). For envs without that constructor flag an ``IgnoreTermination``
        wrapper does the same.
    :param max_episode_steps: the time limit; ``None`` keeps the env's registered one.
    :param seed: when given, the env is reset once with it so later ``reset()`` calls
        continue a seeded stream (and the action space is seeded too).
    """
    try:
        gym.spec(env_id)
    except gym.error.Error as exc:
        raise ValueError(
            f"unknown environment {env_id!r}: use a Gymnasium MuJoCo id such as 'Hopper-v5' or 'Humanoid-v5'"
        ) from exc
    kwargs = dict(env_kwargs)
    wrap_termination = False
    if _accepts_termination_kwarg(env_id):
        kwargs["terminate_when_unhealthy"] = terminate_when_unhealthy
    elif not terminate_when_unhealthy:
        wrap_termination = True
    env = gym.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode, **kwargs)
    if wrap_termination:
        env = IgnoreTermination(env)
    if seed is not None:
        env.reset(seed=int(seed))
        env.action_space.seed(int(seed))
    return env


def training_env(env_id: str, *, seed: int | None = None, horizon: int = TRAINING_HORIZON, **kw: Any) -> gym.Env:
    """The env preference training sees: termination off, every episode ``horizon`` steps."""
    return make_env(env_id, terminate_when_unhealthy=False, max_episode_steps=horizon, seed=seed, **kw)


def evaluation_env(env_id: str, *, seed: int | None = None, **kw: Any) -> gym.Env:
    """The true env (its own termination and time limit): the one returns are reported on."""
    return make_env(env_id, terminate_when_unhealthy=True, seed=seed, **kw)


@lru_cache(maxsize=None)
def env_dt(env_id: str) -> float:
    """Simulated seconds per env step (MuJoCo timestep × frame skip)."""
    env = gym.make(env_id)
    try:
        return float(env.unwrapped.dt)  # type: ignore[attr-defined]
    finally:
        env.close()


def segment_steps(env_id: str, seconds: float = SEGMENT_SECONDS) -> int:
    """Steps in a clip of ``seconds``: 188 on Hopper-v5 (dt 0.008), 100 on Humanoid-v5 (dt 0.015)."""
    if seconds <= 0:
        raise ValueError(f"segment length must be positive seconds, got {seconds}")
    return max(1, int(round(seconds / env_dt(env_id))))


def get_state(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """The MuJoCo state (qpos, qvel) now, copied: what a clip needs to be re-rendered."""
    data = env.unwrapped.data  # type: ignore[attr-defined]
    return np.array(data.qpos, dtype=np.float64), np.array(data.qvel, dtype=np.float64)


def env_spaces(env_id: str) -> tuple[int, int]:
    """(obs_dim, act_dim) of a flat-Box MuJoCo env."""
    env = gym.make(env_id)
    try:
        return int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
    finally:
        env.close()
