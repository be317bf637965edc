"""Running a policy: cutting rollouts into segments, and measuring its true return.

A *policy* here is anything that maps a batch of observations to a batch of actions:
an SB3 model (``.predict``), an SB3 policy, or a plain callable. The optional
*obs normaliser* (an SB3 ``VecNormalize`` or a callable) is applied first, so a policy
trained behind ``VecNormalize`` runs on raw env observations here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, cast

import gymnasium as gym
import numpy as np
import torch

from trainer.envs import evaluation_env, get_state, segment_steps, training_env
from trainer.types import Segment

PolicyFn = Callable[[np.ndarray], np.ndarray]


def _action_bounds(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the action space: a Box in every MuJoCo env (``Env`` types it as any ``Space``)."""
    space = cast(gym.spaces.Box, env.action_space)
    return space.low, space.high


class _Predictor(Protocol):
    def predict(self, observation: np.ndarray, deterministic: bool = ...) -> tuple[np.ndarray, Any]: ...


def as_policy_fn(policy: Any, obs_normalizer: Any = None, *, deterministic: bool = True) -> PolicyFn:
    """Wrap an SB3 model/policy or a callable into ``obs (N, d) -> actions (N, a)``."""
    if obs_normalizer is None:
        norm: Callable[[np.ndarray], np.ndarray] = lambda o: o  # noqa: E731
    elif hasattr(obs_normalizer, "normalize_obs"):
        norm = obs_normalizer.normalize_obs
    elif callable(obs_normalizer):
        norm = obs_normalizer
    else:
        raise TypeError(f"obs_normalizer must be a VecNormalize or a callable, got {type(obs_normalizer).__name__}")
    if hasattr(policy, "predict"):
        predictor: _Predictor = policy

        def fn(obs: np.ndarray) -> np.ndarray:
            actions, _ = predictor.predict(norm(np.asarray(obs, dtype=np.float32)), deterministic=deterministic)
            return np.asarray(actions)

        return fn
    if callable(policy):
        return lambda obs: np.asarray(policy(norm(np.asarray(obs, dtype=np.float32))))
    raise TypeError(f"a policy must have .predict or be callable, got {type(policy).__name__}")


def collect_segments(
    policy: Any,
    env_id: str,
    n_segments: int,
    *,
    seed: int,
    obs_normalizer: Any = None,
    deterministic: bool = False,
    seg_len: int | None = None,
    horizon: int | None = None,
    meta: dict[str, Any] | None = None,
    env: Any = None,
    skip_fallen: bool = False,
) -> list[Segment]:
    """Roll ``policy`` in the training env and cut ``n_segments`` non-overlapping segments.

    Episodes run on the fixed-horizon, no-termination env (``trainer.envs.training_env``)
    unless ``env`` is given. Each episode is cut into consecutive segments of
    ``seg_len`` steps (default: 1.5 s) starting at a random offset in the slack the
    horizon leaves, so clips do not always begin at the reset pose; an episode that ends
    early (a terminating ``env``) drops its incomplete tail.

    Actions are sampled (``deterministic=False``) by default: these are the behaviours
    the agent is currently trying, which is what labels should be about.

    ``skip_fallen``: no segment starts after the step the true env would have ended the
    episode on (``info["env_terminated"]``): the segment the fall happens in is finished
    (it shows the fall), then the next episode begins. Without it, a policy that falls
    early fills most segments with a body lying still, which the training env pays 0 for,
    so pairs of them are ties to a synthetic teacher and nothing to a person.
    """
    if n_segments <= 0:
        return []
    seg_len = segment_steps(env_id) if seg_len is None else int(seg_len)
    rng = np.random.default_rng(seed)
    own_env = env is None
    if own_env:
        env = training_env(env_id, **({"horizon": horizon} if horizon else {}))
    act = as_policy_fn(policy, obs_normalizer, deterministic=deterministic)
    # SB3 samples actions with torch's global RNG: seed a private copy of it.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        try:
            return _cut_segments(env, env_id, act, n_segments, seg_len, rng, seed, meta, skip_fallen)
        finally:
            if own_env:
                env.close()


def _cut_segments(
    env: Any,
    env_id: str,
    act: PolicyFn,
    n_segments: int,
    seg_len: int,
    rng: np.random.Generator,
    seed: int,
    meta: dict[str, Any] | None,
    skip_fallen: bool = False,
) -> list[Segment]:
    segments: list[Segment] = []
    episode = 0
    low, high = env.action_space.low, env.action_space.high
    while len(segments) < n_segments:
        ep_seed = int(rng.integers(2**31 - 1))
        obs, _ = env.reset(seed=ep_seed)
        limit = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000
        slack = limit % seg_len if limit >= seg_len else 0
        offset = int(rng.integers(0, slack + 1))
        buf: dict[str, list[np.ndarray | np.float32]] = {k: [] for k in ("obs", "actions", "rewards", "qpos", "qvel")}
        seg_start = offset
        t = 0
        done = fallen = False
        fell_at: int | None = None  # the first step the true env would have ended the episode on
        while not done and len(segments) < n_segments:
            if skip_fallen and fallen and t >= offset and not buf["actions"]:
                break  # the next segment would start after the fall
            qpos, qvel = get_state(env)
            action = np.clip(act(obs[None])[0], low, high)
            next_obs, reward, terminated, truncated, info = env.step(action)
            if not fallen and info.get("env_terminated"):
                fallen, fell_at = True, t
            if t >= offset:
                buf["obs"].append(np.asarray(obs, dtype=np.float32))
                buf["actions"].append(np.asarray(action, dtype=np.float32))
                buf["rewards"].append(np.float32(reward))
                buf["qpos"].append(qpos)
                buf["qvel"].append(qvel)
                if len(buf["actions"]) == seg_len:
                    seg_meta = dict(
                        meta or {}, seed=int(seed), episode=episode, episode_seed=ep_seed, start_step=seg_start
                    )
                    if fell_at is not None:
                        # Steps from here on come after the end of the true episode.
                        seg_meta["fell_at"] = max(0, fell_at - seg_start)
                    segments.append(
                        Segment(
                            obs=np.stack(buf["obs"]),
                            actions=np.stack(buf["actions"]),
                            true_rewards=np.asarray(buf["rewards"], dtype=np.float32),
                            qpos=np.stack(buf["qpos"]),
                            qvel=np.stack(buf["qvel"]),
                            env_id=env_id,
                            meta=seg_meta,
                        )
                    )
                    buf = {k: [] for k in buf}
                    seg_start = t + 1
            obs = next_obs
            t += 1
            done = bool(terminated or truncated)
        episode += 1
        if episode > 100 * n_segments:
            raise RuntimeError(
                f"no complete {seg_len}-step segment after {episode} episodes of {env_id}: "
                "its episodes end too early; use the no-termination training env"
            )
    return segments


def evaluate(
    policy: Any,
    env_id: str,
    n_episodes: int = 10,
    seed: int = 0,
    *,
    obs_normalizer: Any = None,
    deterministic: bool = True,
) -> tuple[float, float]:
    """Mean and std of the TRUE episode return on the true env (termination on).

    The episodes run in lock-step so that the policy is called once per step for all of
    them. Episode ``k`` is reset with seed ``seed + k``.
    """
    returns = episode_returns(
        policy, env_id, n_episodes, seed, obs_normalizer=obs_normalizer, deterministic=deterministic
    )
    return float(np.mean(returns)), float(np.std(returns))


def episode_returns(
    policy: Any,
    env_id: str,
    n_episodes: int,
    seed: int,
    *,
    obs_normalizer: Any = None,
    deterministic: bool = True,
) -> np.ndarray:
    """True returns of ``n_episodes`` episodes on the evaluation env."""
    if n_episodes <= 0:
        raise ValueError("evaluate needs at least one episode")
    act = as_policy_fn(policy, obs_normalizer, deterministic=deterministic)
    envs = [evaluation_env(env_id) for _ in range(n_episodes)]
    try:
        obs = np.stack([e.reset(seed=seed + k)[0] for k, e in enumerate(envs)])
        returns = np.zeros(n_episodes)
        low, high = _action_bounds(envs[0])
        alive = np.ones(n_episodes, dtype=bool)
        while alive.any():
            idx = np.flatnonzero(alive)
            actions = np.clip(act(obs[idx]), low, high)
            for row, k in enumerate(idx):
                o, r, terminated, truncated, _ = envs[k].step(actions[row])
                returns[k] += float(r)
                obs[k] = o
                if terminated or truncated:
                    alive[k] = False
        return returns
    finally:
        for e in envs:
            e.close()


def random_policy_return(env_id: str, n_episodes: int = 10, seed: int = 0) -> tuple[float, float]:
    """Mean and std of the true return of uniformly random actions (the 0 of normalised
    returns), on the same evaluation env and episode seeds as ``evaluate``."""
    env = evaluation_env(env_id)
    low, high = _action_bounds(env)
    env.close()
    rng = np.random.default_rng(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        return rng.uniform(low, high, size=(len(obs), len(low)))

    returns = episode_returns(act, env_id, n_episodes, seed)
    return float(np.mean(returns)), float(np.std(returns))


def segment_returns(segments: Sequence[Segment]) -> np.ndarray:
    return np.array([s.true_return for s in segments])
