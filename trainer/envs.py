"""Gymnasium MuJoCo environments as the trainer uses them.

Termination is a setting here, not a fixed property of the env, because the moment an
episode ends tells the agent something about the task: a random Hopper falls and its
episode ends after ~30 steps, before a single 1.5 s segment is complete, and an agent
trained on a zero-mean learned reward learns to die or to survive from the episode end
alone. Preference training therefore uses a fixed horizon with termination off
(``training_env``), and evaluation uses the true env with its own termination
(``evaluation_env``). See docs/trainer.md.

With termination off, every step from the one the true env would have ended the episode
on (a fallen Hopper) to the end of the episode pays ``fallen_reward`` (0) instead of the
env's reward: the true env never pays for what happens after its end. Without this, a
fallen Hopper sliding forward earns more forward-velocity reward than a slow hopper,
and synthetic teachers (which judge by this reward) prefer it; in a measured run that
is exactly what PPO learned. The episode return is then the true env's return.
"""

from __future__ import annotations

from functools import cache
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

# The horizon of preference training: every episode runs exactly this long, so that
# episode length carries no task information. Shorter than the true env's 1000 steps
# because after a fall the rest of a no-termination episode is dead time (it pays
# nothing and teaches nothing): in a pilot (true reward, BC start, 200 k steps) 400
# reached a true return of 676 where 1000 reached 175. Two 1.5 s Hopper segments fit.
TRAINING_HORIZON = 400
SEGMENT_SECONDS = 1.5


class IgnoreTermination(gym.Wrapper):
    """Keeps an episode running where the env would terminate (the time limit still ends it).

    From the first step the env would have terminated on until the next reset, every step
    is marked ``info["env_terminated"]`` and, unless ``fallen_reward`` is None, pays
    ``fallen_reward`` instead of the env's reward: the episode is "absorbed", as in the
    true env, where nothing after the end is paid. (Zeroing only the unhealthy steps is
    not enough: a policy that tips over the limits once and recovers keeps its reward
    here but ends its true episode there, and PPO found such policies.)
    """

    def __init__(self, env: gym.Env, fallen_reward: float | None = 0.0) -> None:
        super().__init__(env)
        self.fallen_reward = fallen_reward
        self._ended = False

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._ended = False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._ended = self._ended or bool(terminated)
        if self._ended:
            info["env_terminated"] = True
            if self.fallen_reward is not None:
                reward = self.fallen_reward
        return obs, reward, False, truncated, info


def make_env(
    env_id: str,
    *,
    terminate_when_unhealthy: bool,
    max_episode_steps: int | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    fallen_reward: float | None = 0.0,
    **env_kwargs: Any,
) -> gym.Env:
    """Build ``env_id`` with termination on or off and an optional horizon.

    :param terminate_when_unhealthy: False keeps the episode running where the env
        would end it (``IgnoreTermination``); works for every env, whether or not its
        constructor has such a flag.
    :param fallen_reward: with termination off, the reward of a step the env would have
        terminated on (None: the env's own reward).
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
    # The env keeps its own termination rule; the wrapper only decides what follows it.
    env = gym.make(env_id, max_episode_steps=max_episode_steps, render_mode=render_mode, **env_kwargs)
    if not terminate_when_unhealthy:
        env = IgnoreTermination(env, fallen_reward=fallen_reward)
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


@cache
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
    return max(1, round(seconds / env_dt(env_id)))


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
