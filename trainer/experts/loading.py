"""Using an expert: find a bundled one, read a saved one's ``expert.json``, load it to act,
and play episodes with it (evaluation, and the episodes ``trainer.demos`` records).

An expert directory holds ``model.zip`` (PPO, SAC or TD3; ``expert.json`` says which),
for PPO ``vecnormalize.pkl`` (the observation statistics it was trained with), and
``expert.json``. ``load_expert`` hides the difference between PPO and SAC/TD3 experts: it
always returns something with ``normalize_obs``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from trainer.experts.hyperparameters import OFF_POLICY, algo_class, check_algo, uses_vecnormalize

if TYPE_CHECKING:  # heavy imports stay out of module import time
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
EXPERT_META_FILE = "expert.json"
ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"  # trainer/assets


class IdentityObsNormalizer:
    """Stands in for ``VecNormalize`` for experts trained on raw observations (SAC, TD3).

    ``load_expert`` returns one, so that callers can always write
    ``model.predict(normalizer.normalize_obs(obs))``.
    """

    training = False
    norm_obs = False
    norm_reward = False

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs)

    def __repr__(self) -> str:
        return "IdentityObsNormalizer()"


# --------------------------------------------------------------------------- bundled files


def _asset_name(env_id: str) -> str:
    return env_id.lower()


def bundled_expert_dir(env_id: str) -> Path:
    """Directory of the expert shipped with preflab for ``env_id`` (``load_expert`` reads it)."""
    path = ASSETS_DIR / _asset_name(env_id)
    if not (path / MODEL_FILE).is_file():
        raise FileNotFoundError(
            f"preflab bundles no expert for {env_id!r} (bundled: {_bundled_envs() or 'none'}); "
            f"train one with `preflab expert train --env {env_id} --out DIR`"
        )
    return path


def _bundled_envs() -> str:
    if not ASSETS_DIR.is_dir():
        return ""
    return ", ".join(sorted(p.name for p in ASSETS_DIR.iterdir() if (p / EXPERT_META_FILE).is_file()))


# --------------------------------------------------------------------------- loading


def expert_normalizes_obs(meta: dict[str, Any]) -> bool:
    """Whether the expert described by ``meta`` (expert.json) needs its vecnormalize.pkl."""
    return bool(meta.get("normalize_obs", uses_vecnormalize(meta.get("algo", "ppo"))))


def read_expert_meta(expert_dir: str | Path) -> dict[str, Any]:
    """The expert's ``expert.json``; raises FileNotFoundError naming what is missing."""
    expert_dir = Path(expert_dir)
    holds = f"an expert dir holds {MODEL_FILE}, {EXPERT_META_FILE} and, for PPO experts, {VECNORM_FILE}"
    for name in (MODEL_FILE, EXPERT_META_FILE):
        if not (expert_dir / name).is_file():
            raise FileNotFoundError(
                f"{expert_dir} is not an expert directory: it lacks {name} ({holds}; make one with `preflab expert train`)"
            )
    meta = json.loads((expert_dir / EXPERT_META_FILE).read_text())
    if expert_normalizes_obs(meta) and not (expert_dir / VECNORM_FILE).is_file():
        raise FileNotFoundError(
            f"{expert_dir} is not a complete expert directory: its {meta.get('algo', 'ppo').upper()} expert was trained on "
            f"normalised observations but {VECNORM_FILE} is missing ({holds})"
        )
    return meta


def load_policy(algo: str, model_path: Path, vecnorm_path: Path | None, env_id: str) -> tuple[BaseAlgorithm, Any]:
    """A saved model for acting (not training) and its frozen observation normaliser."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    # A SAC/TD3 model would allocate its full replay buffer on load; acting needs none.
    extra: dict[str, Any] = {"buffer_size": 1} if algo in OFF_POLICY else {}
    model = algo_class(algo).load(str(model_path), device="cpu", **extra)
    if vecnorm_path is None:
        return model, IdentityObsNormalizer()
    import gymnasium as gym

    venv = VecNormalize.load(str(vecnorm_path), DummyVecEnv([lambda: gym.make(env_id)]))
    venv.training = False
    venv.norm_reward = False
    return model, venv


def load_expert(expert_dir: str | Path) -> tuple[BaseAlgorithm, VecNormalize | IdentityObsNormalizer]:
    """The expert's SB3 model (PPO, SAC or TD3, per ``expert.json``'s ``algo``; PPO when
    it names none) and its frozen observation normaliser.

    Normalise a raw observation with ``normalizer.normalize_obs(obs)`` before
    ``model.predict``: for PPO experts that is their ``VecNormalize`` (``training=False``,
    so it stays fixed), for SAC/TD3 an ``IdentityObsNormalizer``.
    """
    import torch

    torch.set_num_threads(1)
    expert_dir = Path(expert_dir)
    meta = read_expert_meta(expert_dir)
    try:
        algo = check_algo(meta.get("algo", "ppo"))
    except ValueError as exc:
        raise ValueError(f"{expert_dir / EXPERT_META_FILE}: {exc}") from exc
    vecnorm = expert_dir / VECNORM_FILE if expert_normalizes_obs(meta) else None
    return load_policy(algo, expert_dir / MODEL_FILE, vecnorm, meta["env_id"])


# --------------------------------------------------------------------------- playing


def _run_episodes(
    model: BaseAlgorithm,
    vecnorm: Any,
    env_id: str,
    n_episodes: int,
    seed: int,
    deterministic: bool,
    record: bool,
    action_noise: float = 0.0,
) -> tuple[list[float], list[int], list[dict[str, np.ndarray]]]:
    """Episode ``i`` reset with ``seed + i``. ``action_noise`` > 0: the env runs the
    expert's action plus Gaussian noise of that share of each action's half range (its own
    stream per episode, from the episode's seed) while the recorded action is the
    expert's own (DART: the demos show how the expert recovers from where noise took it)."""
    import gymnasium as gym

    env = gym.make(env_id)
    expected = model.observation_space.shape
    if env.observation_space.shape != expected:
        raise ValueError(
            f"the expert was trained on observations of shape {expected}, but {env_id} gives "
            f"{env.observation_space.shape}; use the env the expert was trained on"
        )
    returns, lengths, episodes = [], [], []
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            noise_rng = np.random.default_rng([seed + i, 11])
            rows: dict[str, list] = {"obs": [], "actions": [], "rewards": [], "terminals": []}
            total, steps, done = 0.0, 0, False
            box = cast(Any, env.action_space)  # MuJoCo: a Box
            half = (box.high - box.low) / 2
            while not done:
                act, _ = model.predict(vecnorm.normalize_obs(obs[None]).astype(np.float32), deterministic=deterministic)
                act = np.clip(act[0], box.low, box.high)
                run = act
                if action_noise > 0:
                    run = np.clip(act + action_noise * half * noise_rng.standard_normal(act.shape), box.low, box.high)
                nxt, rew, term, trunc, _ = env.step(run)
                if record:
                    rows["obs"].append(obs)
                    rows["actions"].append(act)
                    rows["rewards"].append(rew)
                    rows["terminals"].append(term)
                total += float(rew)
                steps += 1
                obs, done = nxt, term or trunc
            returns.append(total)
            lengths.append(steps)
            if record:
                episodes.append({k: np.asarray(v) for k, v in rows.items()})
    finally:
        env.close()
    return returns, lengths, episodes


def evaluate_policy(
    model: BaseAlgorithm, vecnorm: Any, env_id: str, n_episodes: int, seed: int = 0, deterministic: bool = True
) -> tuple[list[float], list[int]]:
    """True returns and lengths of ``n_episodes`` episodes (seeds ``seed``, ``seed+1``, …).

    ``vecnorm`` is anything with ``normalize_obs`` (what ``load_expert`` returns)."""
    returns, lengths, _ = _run_episodes(model, vecnorm, env_id, n_episodes, seed, deterministic, record=False)
    return returns, lengths


def evaluate_expert(
    expert_dir: str | Path, n_episodes: int = 10, seed: int = 1_000_000, deterministic: bool = True
) -> tuple[list[float], list[int]]:
    """Returns and lengths of the expert in ``expert_dir`` on its own env."""
    meta = read_expert_meta(expert_dir)
    model, vecnorm = load_expert(expert_dir)
    return evaluate_policy(model, vecnorm, meta["env_id"], n_episodes, seed, deterministic)
