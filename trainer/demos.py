"""Expert demonstrations: train an expert, collect its demos, import demos made elsewhere.

The BC stage only needs a :class:`trainer.types.Demos`; this module is every way to get
one. An expert is an SB3 PPO policy trained on the env's true reward with observation
normalisation (``VecNormalize``), saved as a directory::

    model.zip          the SB3 model (PPO.load)
    vecnormalize.pkl   the observation statistics the policy was trained with
    expert.json        provenance: env id, steps, seed, eval return, wall time, command

Training writes checkpoints (model + statistics + ``train_state.json``) to a separate
directory so that a long run (Humanoid takes hours) can be stopped and resumed.
Demos always hold *raw* observations and the env's true rewards: BC saves its own
normalisation, and an importer cannot know another expert's statistics.
"""

from __future__ import annotations

import json
import math
import platform
import re
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trainer.types import DemoFormatError, Demos

if TYPE_CHECKING:  # heavy imports stay out of module import time
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
EXPERT_META_FILE = "expert.json"
TRAIN_STATE_FILE = "train_state.json"
ASSETS_DIR = Path(__file__).resolve().parent / "assets"
_CKPT_RE = re.compile(r"^expert_(\d+)_steps\.zip$")

Log = Callable[[str], None]

# PPO settings per env. Hopper follows rl-baselines3-zoo's tuned Hopper entry (small
# learning rate, long GAE horizon, 256x256 ReLU nets, low initial std) with a larger
# minibatch, which is faster on one CPU core for the same result.
_HOPPER_PPO: dict[str, Any] = {
    "n_steps": 512,
    "batch_size": 64,
    "n_epochs": 5,
    "gamma": 0.999,
    "gae_lambda": 0.99,
    "learning_rate": 9.8e-5,
    "ent_coef": 0.0023,
    "clip_range": 0.2,
    "max_grad_norm": 0.7,
    "vf_coef": 0.84,
    "policy_kwargs": {"log_std_init": -2.0, "ortho_init": False, "net_arch": [256, 256], "activation_fn": "relu"},
}
# Anything else starts from SB3's MuJoCo-style defaults; pass ``hyperparams`` to tune.
_DEFAULT_PPO: dict[str, Any] = {
    "n_steps": 2048,
    "batch_size": 64,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
    "policy_kwargs": {"net_arch": [256, 256], "activation_fn": "tanh"},
}
PPO_HYPERPARAMS: dict[str, dict[str, Any]] = {"Hopper-v5": _HOPPER_PPO}


def default_hyperparams(env_id: str) -> dict[str, Any]:
    """The PPO keyword arguments ``train_expert`` uses for ``env_id`` (a fresh copy)."""
    return json.loads(json.dumps(PPO_HYPERPARAMS.get(env_id, _DEFAULT_PPO)))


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


def bundled_demos_path(env_id: str) -> Path:
    """Demo file shipped with preflab for ``env_id`` (``Demos.load`` reads it)."""
    path = ASSETS_DIR / _asset_name(env_id) / "demos.npz"
    if not path.is_file():
        raise FileNotFoundError(
            f"preflab bundles no demos for {env_id!r} (bundled: {_bundled_envs() or 'none'}); "
            f"collect some with `preflab demos collect --expert DIR --episodes 10 --out FILE`"
        )
    return path


def _bundled_envs() -> str:
    if not ASSETS_DIR.is_dir():
        return ""
    return ", ".join(sorted(p.name for p in ASSETS_DIR.iterdir() if (p / EXPERT_META_FILE).is_file()))


# --------------------------------------------------------------------------- training


@dataclass
class ExpertResult:
    """What ``train_expert`` produced: where it is and how good it is."""

    out_dir: Path
    timesteps: int
    mean_return: float
    std_return: float
    wall_time_s: float


def _make_vec_env(env_id: str, seed: int, n_envs: int):
    from stable_baselines3.common.env_util import make_vec_env

    # make_vec_env wraps each env in Monitor *inside* VecNormalize, so the episode
    # returns SB3 logs are the true, unnormalised ones.
    return make_vec_env(env_id, n_envs=n_envs, seed=seed)


def _resolve_policy_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    import torch.nn as nn

    out = dict(kwargs)
    act = out.get("activation_fn")
    if isinstance(act, str):
        table = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
        if act not in table:
            raise ValueError(f"unknown activation_fn {act!r}; use one of {sorted(table)}")
        out["activation_fn"] = table[act]
    return out


def latest_checkpoint(checkpoint_dir: str | Path) -> tuple[Path, Path, int] | None:
    """``(model_zip, vecnormalize_pkl, timesteps)`` of the newest complete checkpoint, or None."""
    ckpt_dir = Path(checkpoint_dir)
    if not ckpt_dir.is_dir():
        return None
    found = []
    for p in ckpt_dir.iterdir():
        m = _CKPT_RE.match(p.name)
        if m:
            steps = int(m.group(1))
            stats = ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl"
            if stats.is_file():  # a checkpoint interrupted between its two files is skipped
                found.append((steps, p, stats))
    if not found:
        return None
    steps, model, stats = max(found)
    return model, stats, steps


def _save_checkpoint(model: "PPO", ckpt_dir: Path, state: dict[str, Any], keep: int) -> None:
    steps = int(model.num_timesteps)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    # Stats first, model second: latest_checkpoint() keys on the model file, so a crash
    # between the two leaves the previous checkpoint as the latest complete one.
    vecnorm = model.get_vec_normalize_env()
    assert vecnorm is not None
    vecnorm.save(str(ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl"))
    tmp = ckpt_dir / f"tmp_expert_{steps}_steps.zip"
    model.save(str(tmp))
    tmp.replace(ckpt_dir / f"expert_{steps}_steps.zip")
    _write_json(ckpt_dir / TRAIN_STATE_FILE, dict(state, timesteps=steps))
    # Prune old checkpoints; a Humanoid run writes hundreds otherwise.
    olds = sorted(
        (int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name)) and int(m.group(1)) != steps
    )
    for old_steps, p in olds[: max(0, len(olds) - (keep - 1))]:
        p.unlink(missing_ok=True)
        (ckpt_dir / f"expert_vecnormalize_{old_steps}_steps.pkl").unlink(missing_ok=True)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def train_expert(
    env_id: str,
    out_dir: str | Path,
    total_timesteps: int,
    seed: int = 0,
    algo: str = "ppo",
    *,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 50_000,
    keep_checkpoints: int = 3,
    resume: bool = False,
    n_envs: int = 1,
    hyperparams: dict[str, Any] | None = None,
    eval_episodes: int = 10,
    log_every: int = 10_000,
    log: Log = print,
    command: str | None = None,
) -> ExpertResult:
    """Train a PPO expert on ``env_id``'s true reward and save it to ``out_dir``.

    Checkpoints go to ``checkpoint_dir`` (default ``out_dir/checkpoints``; keep them out of
    anything you ship) every ``checkpoint_every`` steps and when interrupted (Ctrl-C).
    With ``resume=True`` training continues from the newest checkpoint there, with the
    settings it was started with, up to ``total_timesteps`` in all.
    """
    if algo != "ppo":
        raise ValueError(f"algo {algo!r} is not supported; only 'ppo' is")
    if total_timesteps <= 0:
        raise ValueError(f"total_timesteps must be positive, got {total_timesteps}")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    out_dir = Path(out_dir)
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else out_dir / "checkpoints"
    command = command if command is not None else shlex.join(sys.argv)

    prior_wall = 0.0
    latest = latest_checkpoint(ckpt_dir) if resume else None
    if resume and latest is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {ckpt_dir}; start without --resume")
    if latest is not None:
        state_path = ckpt_dir / TRAIN_STATE_FILE
        state = json.loads(state_path.read_text()) if state_path.is_file() else {}
        if state.get("env_id", env_id) != env_id:
            raise ValueError(f"checkpoints in {ckpt_dir} are for {state['env_id']!r}, not {env_id!r}")
        seed = int(state.get("seed", seed))
        n_envs = int(state.get("n_envs", n_envs))
        params = state.get("hyperparams") or default_hyperparams(env_id)
        prior_wall = float(state.get("wall_time_s", 0.0))
        model_path, stats_path, done_steps = latest
        venv = VecNormalize.load(str(stats_path), _make_vec_env(env_id, seed + done_steps, n_envs))
        venv.training, venv.norm_reward = True, True
        model = PPO.load(str(model_path), env=venv, device="cpu")
        log(f"resuming {env_id} from {model_path.name} ({done_steps} steps, {prior_wall:.0f} s so far)")
    else:
        params = default_hyperparams(env_id) if hyperparams is None else json.loads(json.dumps(hyperparams))
        ppo_kwargs = dict(params)
        ppo_kwargs["policy_kwargs"] = _resolve_policy_kwargs(ppo_kwargs.get("policy_kwargs", {}))
        venv = VecNormalize(_make_vec_env(env_id, seed, n_envs), norm_obs=True, norm_reward=True, gamma=params.get("gamma", 0.99))
        model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **ppo_kwargs)
        done_steps = 0
    state = {
        "env_id": env_id,
        "algo": algo,
        "seed": seed,
        "n_envs": n_envs,
        "hyperparams": params,
        "total_timesteps": total_timesteps,
        "command": command,
    }
    remaining = total_timesteps - int(model.num_timesteps)
    t0 = time.monotonic()

    def wall() -> float:
        return prior_wall + time.monotonic() - t0

    class _Progress(BaseCallback):
        """Prints steps/s and recent true returns; writes checkpoints on schedule."""

        def __init__(self) -> None:
            super().__init__()
            self._last_log = self._last_ckpt = done_steps
            self._t_last, self._n_last = time.monotonic(), done_steps

        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            if n - self._last_log >= log_every:
                now = time.monotonic()
                rate = (n - self._n_last) / max(now - self._t_last, 1e-9)
                eps = [e["r"] for e in self.model.ep_info_buffer]
                ret = f"mean return {np.mean(eps):8.1f} (last {len(eps)} episodes)" if eps else "no episode finished yet"
                eta = (total_timesteps - n) / max(rate, 1e-9)
                log(f"{n:>9,d}/{total_timesteps:,d} steps  {rate:6.0f} steps/s  {ret}  eta {eta / 60:5.1f} min")
                self._last_log, self._t_last, self._n_last = n, now, n
            if n - self._last_ckpt >= checkpoint_every:
                _save_checkpoint(self.model, ckpt_dir, dict(state, wall_time_s=wall()), keep_checkpoints)
                self._last_ckpt = n
            return True

    if remaining > 0:
        log(f"training PPO on {env_id}: {remaining:,d} steps to go, checkpoints in {ckpt_dir}")
        try:
            model.learn(total_timesteps=remaining, callback=_Progress(), reset_num_timesteps=False)
        except KeyboardInterrupt:
            _save_checkpoint(model, ckpt_dir, dict(state, wall_time_s=wall()), keep_checkpoints)
            log(f"interrupted at {model.num_timesteps:,d} steps; checkpoint saved, continue with --resume")
            raise
        _save_checkpoint(model, ckpt_dir, dict(state, wall_time_s=wall()), keep_checkpoints)
    train_wall = wall()

    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / ("tmp_" + MODEL_FILE)
    model.save(str(tmp), exclude=["rollout_buffer"])
    tmp.replace(out_dir / MODEL_FILE)
    vecnorm = model.get_vec_normalize_env()
    assert vecnorm is not None
    vecnorm.save(str(out_dir / VECNORM_FILE))

    returns, lengths = evaluate_policy(model, vecnorm, env_id, eval_episodes, seed=seed + 1_000_000)
    meta = {
        "env_id": env_id,
        "algo": algo,
        "timesteps": int(model.num_timesteps),
        "seed": seed,
        "n_envs": n_envs,
        "hyperparams": params,
        "eval": {
            "episodes": eval_episodes,
            "deterministic": True,
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "mean_length": float(np.mean(lengths)),
            "seed": seed + 1_000_000,
        },
        "wall_time_s": round(train_wall, 1),
        "command": command,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "versions": _versions(),
    }
    _write_json(out_dir / EXPERT_META_FILE, meta)
    log(
        f"expert saved to {out_dir}: {meta['timesteps']:,d} steps, eval return "
        f"{meta['eval']['mean_return']:.1f} ± {meta['eval']['std_return']:.1f} over {eval_episodes} episodes, "
        f"{train_wall / 60:.1f} min"
    )
    return ExpertResult(out_dir, meta["timesteps"], meta["eval"]["mean_return"], meta["eval"]["std_return"], train_wall)


def _versions() -> dict[str, str]:
    import gymnasium
    import mujoco
    import stable_baselines3
    import torch

    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
        "torch": torch.__version__,
    }


# --------------------------------------------------------------------------- using an expert


def read_expert_meta(expert_dir: str | Path) -> dict[str, Any]:
    """The expert's ``expert.json``; raises FileNotFoundError naming what is missing."""
    expert_dir = Path(expert_dir)
    for name in (MODEL_FILE, VECNORM_FILE, EXPERT_META_FILE):
        if not (expert_dir / name).is_file():
            raise FileNotFoundError(
                f"{expert_dir} is not an expert directory: it lacks {name} "
                f"(an expert dir holds {MODEL_FILE}, {VECNORM_FILE}, {EXPERT_META_FILE}; "
                f"make one with `preflab expert train`)"
            )
    return json.loads((expert_dir / EXPERT_META_FILE).read_text())


def load_expert(expert_dir: str | Path) -> tuple["PPO", "VecNormalize"]:
    """The expert's PPO model and its frozen observation normaliser.

    Normalise a raw observation with ``vecnormalize.normalize_obs(obs)`` before
    ``model.predict``; the normaliser is set to ``training=False`` so it stays fixed.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    expert_dir = Path(expert_dir)
    meta = read_expert_meta(expert_dir)
    env_id = meta["env_id"]
    import gymnasium as gym

    venv = VecNormalize.load(str(expert_dir / VECNORM_FILE), DummyVecEnv([lambda: gym.make(env_id)]))
    venv.training = False
    venv.norm_reward = False
    model = PPO.load(str(expert_dir / MODEL_FILE), device="cpu")
    return model, venv


def _run_episodes(
    model: "PPO",
    vecnorm: "VecNormalize",
    env_id: str,
    n_episodes: int,
    seed: int,
    deterministic: bool,
    record: bool,
) -> tuple[list[float], list[int], list[dict[str, np.ndarray]]]:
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
            rows: dict[str, list] = {"obs": [], "actions": [], "rewards": [], "terminals": []}
            total, steps, done = 0.0, 0, False
            while not done:
                act, _ = model.predict(vecnorm.normalize_obs(obs[None]).astype(np.float32), deterministic=deterministic)
                act = np.clip(act[0], env.action_space.low, env.action_space.high)
                nxt, rew, term, trunc, _ = env.step(act)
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
    model: "PPO", vecnorm: "VecNormalize", env_id: str, n_episodes: int, seed: int = 0, deterministic: bool = True
) -> tuple[list[float], list[int]]:
    """True returns and lengths of ``n_episodes`` episodes (seeds ``seed``, ``seed+1``, …)."""
    returns, lengths, _ = _run_episodes(model, vecnorm, env_id, n_episodes, seed, deterministic, record=False)
    return returns, lengths


def evaluate_expert(
    expert_dir: str | Path, n_episodes: int = 10, seed: int = 1_000_000, deterministic: bool = True
) -> tuple[list[float], list[int]]:
    """Returns and lengths of the expert in ``expert_dir`` on its own env."""
    meta = read_expert_meta(expert_dir)
    model, vecnorm = load_expert(expert_dir)
    return evaluate_policy(model, vecnorm, meta["env_id"], n_episodes, seed, deterministic)


def collect_demos(
    expert_dir: str | Path,
    env_id: str | None = None,
    n_episodes: int = 10,
    seed: int = 0,
    deterministic: bool = True,
    command: str | None = None,
) -> Demos:
    """Roll the expert out for ``n_episodes`` full episodes and keep raw obs and true rewards.

    ``env_id`` defaults to the expert's own; episode ``i`` is reset with ``seed + i``.
    """
    meta = read_expert_meta(expert_dir)
    env_id = env_id or meta["env_id"]
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    model, vecnorm = load_expert(expert_dir)
    returns, lengths, episodes = _run_episodes(model, vecnorm, env_id, n_episodes, seed, deterministic, record=True)
    demos = Demos(
        obs=np.concatenate([e["obs"] for e in episodes]).astype(np.float32),
        actions=np.concatenate([e["actions"] for e in episodes]).astype(np.float32),
        rewards=np.concatenate([e["rewards"] for e in episodes]).astype(np.float32),
        terminals=np.concatenate([e["terminals"] for e in episodes]).astype(bool),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "expert",
            "expert_dir": str(expert_dir),
            "expert_timesteps": meta.get("timesteps"),
            "expert_return": {"mean": float(np.mean(returns)), "std": float(np.std(returns))},
            "expert_train_eval": meta.get("eval"),
            "seed": seed,
            "deterministic": deterministic,
            "command": command if command is not None else shlex.join(sys.argv),
            "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        },
    )
    return demos
