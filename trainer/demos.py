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

import contextlib
import json
import platform
import re
import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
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

# PPO settings per env. For Hopper, SB3's defaults (64x64 tanh nets, 2048-step rollouts,
# 10 epochs, gamma 0.99) with VecNormalize learn to hop; rl-baselines3-zoo's tuned entry
# (gamma 0.999, 256x256, log_std -2) sat in the "stand still for 1000 steps" optimum
# (return ~1,030 deterministic) after 500k steps here, see docs/benchmarks-render.md.
_HOPPER_PPO: dict[str, Any] = {
    "n_steps": 2048,
    "batch_size": 64,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {},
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
    # Per-checkpoint state (wall time so far, settings) so resuming from any checkpoint
    # is exact; train_state.json is the newest one, for people reading the directory.
    _write_json(ckpt_dir / f"expert_state_{steps}_steps.json", dict(state, timesteps=steps))
    _write_json(ckpt_dir / TRAIN_STATE_FILE, dict(state, timesteps=steps))
    # Prune old checkpoints; a Humanoid run writes hundreds otherwise.
    olds = sorted(
        (int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name)) and int(m.group(1)) != steps
    )
    for old_steps, p in olds[: max(0, len(olds) - (keep - 1))]:
        p.unlink(missing_ok=True)
        (ckpt_dir / f"expert_vecnormalize_{old_steps}_steps.pkl").unlink(missing_ok=True)
        (ckpt_dir / f"expert_state_{old_steps}_steps.json").unlink(missing_ok=True)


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
    prior_commands: list[str] = []
    latest = latest_checkpoint(ckpt_dir) if resume else None
    if resume and latest is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {ckpt_dir}; start without --resume")
    if latest is not None:
        state_path = ckpt_dir / f"expert_state_{latest[2]}_steps.json"
        if not state_path.is_file():  # checkpoints written before per-checkpoint state
            state_path = ckpt_dir / TRAIN_STATE_FILE
        state = json.loads(state_path.read_text()) if state_path.is_file() else {}
        if state.get("env_id", env_id) != env_id:
            raise ValueError(f"checkpoints in {ckpt_dir} are for {state['env_id']!r}, not {env_id!r}")
        seed = int(state.get("seed", seed))
        n_envs = int(state.get("n_envs", n_envs))
        params = state.get("hyperparams") or default_hyperparams(env_id)
        prior_wall = float(state.get("wall_time_s", 0.0))
        prior_commands = list(state.get("commands") or [state["command"]] if "command" in state else [])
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
        "commands": [*prior_commands, command],  # every invocation that trained this run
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
            with _sigterm_as_interrupt():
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
        "commands": state["commands"],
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


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM (``kill``, a container stop) like Ctrl-C, so a checkpoint is written."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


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


# --------------------------------------------------------------------------- importers


def _check_env_dims(demos_obs: np.ndarray, demos_act: np.ndarray, env_id: str | None, source: str) -> None:
    """Refuse demos whose obs/action widths do not match ``env_id`` (BC would fail later, obscurely)."""
    if env_id is None:
        return
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as exc:
        raise DemoFormatError(f"{source}: cannot make env {env_id!r} to check the demos against it: {exc}") from exc
    try:
        obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    finally:
        env.close()
    if obs_shape is None or len(obs_shape) != 1 or act_shape is None or len(act_shape) != 1:
        raise DemoFormatError(f"{source}: {env_id} has non-vector spaces {obs_shape}/{act_shape}; only Box spaces are supported")
    if demos_obs.shape[1] != obs_shape[0]:
        raise DemoFormatError(
            f"{source}: observations have {demos_obs.shape[1]} dims but {env_id} observations have {obs_shape[0]}; "
            f"these demos are for another env (pass the right --env)"
        )
    if demos_act.shape[1] != act_shape[0]:
        raise DemoFormatError(
            f"{source}: actions have {demos_act.shape[1]} dims but {env_id} actions have {act_shape[0]}; "
            f"these demos are for another env (pass the right --env)"
        )


def _as_2d(name: str, arr: np.ndarray, source: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
        raise DemoFormatError(f"{source}: '{name}' holds {arr.dtype} values, not numbers (dict/tuple spaces are not supported)")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DemoFormatError(f"{source}: '{name}' must be 2-D (steps, dims), got shape {arr.shape}")
    return arr.astype(np.float32)


def _minari_paths(path: Path) -> tuple[Path, Path | None]:
    """Locate ``main_data.hdf5`` (and ``metadata.json``) from a dataset dir, its data/ dir or the file."""
    if path.is_file():
        meta = path.parent / "metadata.json"
        return path, meta if meta.is_file() else None
    for data_dir in (path / "data", path):
        h5 = data_dir / "main_data.hdf5"
        if h5.is_file():
            meta = data_dir / "metadata.json"
            return h5, meta if meta.is_file() else None
    raise DemoFormatError(
        f"{path} is not a Minari dataset: no main_data.hdf5 in it or in {path / 'data'} "
        f"(Minari datasets live in ~/.minari/datasets/<id>/data/; only the hdf5 format is supported)"
    )


def _env_id_from_spec(spec: Any) -> str | None:
    if isinstance(spec, bytes):
        spec = spec.decode()
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except json.JSONDecodeError:
            return None
    if isinstance(spec, dict) and isinstance(spec.get("id"), str):
        return spec["id"]
    return None


def import_minari(path: str | Path, env_id: str | None = None) -> Demos:
    """Read a Minari dataset (hdf5 storage) into :class:`Demos`.

    Minari stores one group ``episode_{i}`` per episode with ``observations`` (T+1 rows:
    the final observation is kept), ``actions``, ``rewards``, ``terminations`` and
    ``truncations`` (T rows). The env id comes from ``env_spec`` in the dataset metadata
    unless ``env_id`` is given; observations are checked against that env.
    """
    import h5py

    src = Path(path)
    if not src.exists():
        raise DemoFormatError(f"Minari dataset {src} does not exist")
    h5_path, meta_path = _minari_paths(src)
    meta: dict[str, Any] = {}
    if meta_path is not None:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DemoFormatError(f"{meta_path} is not valid JSON: {exc}") from exc
        if meta.get("data_format", "hdf5") != "hdf5":
            raise DemoFormatError(f"{src} uses Minari's {meta['data_format']!r} storage; only 'hdf5' is supported")
    obs_l, act_l, rew_l, term_l, lengths = [], [], [], [], []
    try:
        with h5py.File(h5_path, "r") as f:
            if not meta:  # datasets written before Minari moved metadata to metadata.json
                meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            names = [k for k in f.keys() if k.startswith("episode_")]
            if not names:
                raise DemoFormatError(f"{h5_path} holds no 'episode_<i>' groups; it holds {sorted(f.keys())[:10]}")
            names.sort(key=lambda k: int(k.split("_", 1)[1]) if k.split("_", 1)[1].isdigit() else -1)
            for name in names:
                g = f[name]
                missing = [k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in g]
                if missing:
                    raise DemoFormatError(f"{h5_path}: {name} lacks {missing}; it holds {sorted(g.keys())}")
                if isinstance(g["observations"], h5py.Group) or isinstance(g["actions"], h5py.Group):
                    raise DemoFormatError(
                        f"{h5_path}: {name} has dict/tuple observations or actions; only flat Box spaces are supported"
                    )
                where = f"{h5_path}:{name}"
                obs = _as_2d("observations", g["observations"][()], where)
                act = _as_2d("actions", g["actions"][()], where)
                rew = np.asarray(g["rewards"][()], dtype=np.float32).reshape(-1)
                term = np.asarray(g["terminations"][()]).astype(bool).reshape(-1)
                n = len(act)
                if n == 0:
                    raise DemoFormatError(f"{where} has no steps")
                if len(obs) not in (n, n + 1):
                    raise DemoFormatError(
                        f"{where}: 'observations' has {len(obs)} rows; Minari episodes have one more than "
                        f"'actions' ({n} rows), so expected {n + 1}"
                    )
                if len(rew) != n or len(term) != n:
                    raise DemoFormatError(
                        f"{where}: 'rewards' ({len(rew)}) and 'terminations' ({len(term)}) must have as many rows as 'actions' ({n})"
                    )
                obs_l.append(obs[:n])
                act_l.append(act)
                rew_l.append(rew)
                term_l.append(term)
                lengths.append(n)
    except OSError as exc:
        raise DemoFormatError(f"{h5_path} is not a readable HDF5 file: {exc}") from exc
    obs_dims = {o.shape[1] for o in obs_l}
    act_dims = {a.shape[1] for a in act_l}
    if len(obs_dims) > 1 or len(act_dims) > 1:
        raise DemoFormatError(f"{h5_path}: episodes disagree on widths (obs {sorted(obs_dims)}, actions {sorted(act_dims)})")
    env_id = env_id or _env_id_from_spec(meta.get("env_spec"))
    obs_all, act_all = np.concatenate(obs_l), np.concatenate(act_l)
    _check_env_dims(obs_all, act_all, env_id, str(src))
    rewards = np.concatenate(rew_l)
    return Demos(
        obs=obs_all,
        actions=act_all,
        rewards=rewards,
        terminals=np.concatenate(term_l),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "minari",
            "source_path": str(src),
            "dataset_id": meta.get("dataset_id"),
            "expert_return": _return_stats(rewards, lengths),
            "command": shlex.join(sys.argv),
            "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        },
    )


def _return_stats(rewards: np.ndarray, lengths: list[int]) -> dict[str, float] | None:
    if np.all(np.isnan(rewards)):
        return None
    rets = [float(np.sum(r)) for r in np.split(rewards, np.cumsum(lengths)[:-1])]
    return {"mean": float(np.mean(rets)), "std": float(np.std(rets))}


def import_imitation(path: str | Path, env_id: str | None = None) -> Demos:
    """Read trajectories saved by the ``imitation`` library into :class:`Demos`.

    Two layouts: the ``.npz`` of ``imitation.data.types.save`` (up to 0.3; flat ``obs``
    with one extra final observation per trajectory, ``acts``, ``terminal`` per
    trajectory, ``indices`` = split points of ``acts``, optional ``rews``; the pickled
    ``infos`` are never loaded), and the HuggingFace ``datasets`` directory of newer
    versions (needs ``pip install datasets``). Without ``rews`` rewards are NaN. Pickle
    files are refused: loading one runs arbitrary code.
    """
    src = Path(path)
    if not src.exists():
        raise DemoFormatError(f"imitation trajectories {src} do not exist")
    if src.is_dir():
        trajs = _imitation_hf_trajectories(src)
    else:
        trajs = _imitation_npz_trajectories(src)
    if not trajs:
        raise DemoFormatError(f"{src} holds no trajectories")
    obs_l, act_l, rew_l, term_l, lengths = [], [], [], [], []
    for i, (obs, acts, rews, terminal) in enumerate(trajs):
        where = f"{src} trajectory {i}"
        obs, acts = _as_2d("obs", obs, where), _as_2d("acts", acts, where)
        n = len(acts)
        if n == 0:
            raise DemoFormatError(f"{where} has no steps")
        if len(obs) != n + 1:
            raise DemoFormatError(f"{where}: 'obs' has {len(obs)} rows; imitation keeps len(acts)+1 = {n + 1}")
        rews = np.full(n, np.nan, np.float32) if rews is None else np.asarray(rews, np.float32).reshape(-1)
        if len(rews) != n:
            raise DemoFormatError(f"{where}: 'rews' has {len(rews)} rows, 'acts' has {n}")
        term = np.zeros(n, bool)
        term[-1] = bool(terminal)
        obs_l.append(obs[:n])
        act_l.append(acts)
        rew_l.append(rews)
        term_l.append(term)
        lengths.append(n)
    if len({o.shape[1] for o in obs_l}) > 1 or len({a.shape[1] for a in act_l}) > 1:
        raise DemoFormatError(f"{src}: trajectories disagree on observation or action widths")
    obs_all, act_all = np.concatenate(obs_l), np.concatenate(act_l)
    _check_env_dims(obs_all, act_all, env_id, str(src))
    rewards = np.concatenate(rew_l)
    return Demos(
        obs=obs_all,
        actions=act_all,
        rewards=rewards,
        terminals=np.concatenate(term_l),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "imitation",
            "source_path": str(src),
            "expert_return": _return_stats(rewards, lengths),
            "command": shlex.join(sys.argv),
            "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        },
    )


_Traj = tuple[np.ndarray, np.ndarray, "np.ndarray | None", bool]


def _imitation_npz_trajectories(src: Path) -> list[_Traj]:
    try:
        data = np.load(src, allow_pickle=False)
    except ValueError as exc:
        raise DemoFormatError(
            f"{src} is a pickle, not an npz; preflab does not load pickles (they can run code). "
            f"Re-save the trajectories with imitation's `serialize.save` or as npz"
        ) from exc
    except Exception as exc:
        raise DemoFormatError(f"{src} is not a readable .npz file: {exc}") from exc
    if not hasattr(data, "files"):
        raise DemoFormatError(f"{src} holds a single array, not imitation's npz (obs, acts, terminal, indices)")
    missing = [k for k in ("obs", "acts", "terminal", "indices") if k not in data.files]
    if missing:
        raise DemoFormatError(f"{src} is not imitation's trajectory npz: it lacks {missing}; it holds {sorted(data.files)}")
    try:
        obs, acts, terminal = data["obs"], data["acts"], np.asarray(data["terminal"]).reshape(-1)
        indices = np.asarray(data["indices"]).astype(np.int64).reshape(-1)
        rews = data["rews"] if "rews" in data.files else None
    except ValueError as exc:  # an object array needs pickle
        raise DemoFormatError(f"{src}: a field is a pickled object array; only numeric arrays are read") from exc
    n_traj = len(indices) + 1
    if len(terminal) != n_traj:
        raise DemoFormatError(f"{src}: 'terminal' has {len(terminal)} entries but 'indices' splits {n_traj} trajectories")
    if np.any(np.diff(indices) <= 0) or (len(indices) and (indices[0] <= 0 or indices[-1] >= len(acts))):
        raise DemoFormatError(f"{src}: 'indices' must be increasing split points inside 'acts' (0 < i < {len(acts)})")
    if len(obs) != len(acts) + n_traj:
        raise DemoFormatError(
            f"{src}: 'obs' has {len(obs)} rows; with {len(acts)} actions in {n_traj} trajectories it needs "
            f"{len(acts) + n_traj} (one final observation per trajectory)"
        )
    if rews is not None and len(rews) != len(acts):
        raise DemoFormatError(f"{src}: 'rews' has {len(rews)} rows but 'acts' has {len(acts)}")
    obs_split = np.split(obs, indices + np.arange(1, n_traj))
    acts_split = np.split(acts, indices)
    rews_split = np.split(rews, indices) if rews is not None else [None] * n_traj
    return [(o, a, r, bool(t)) for o, a, r, t in zip(obs_split, acts_split, rews_split, terminal)]


def _imitation_hf_trajectories(src: Path) -> list[_Traj]:
    if not (src / "dataset_info.json").is_file() and not (src / "state.json").is_file():
        raise DemoFormatError(f"{src} is a directory but not a saved HuggingFace dataset (no dataset_info.json/state.json)")
    try:
        import datasets  # type: ignore[import-not-found]
    except ImportError as exc:
        raise DemoFormatError(
            f"{src} is imitation's HuggingFace-datasets format; reading it needs `pip install datasets` "
            f"(or save the trajectories as npz)"
        ) from exc
    ds = datasets.load_from_disk(str(src))
    missing = [k for k in ("obs", "acts", "terminal") if k not in ds.column_names]
    if missing:
        raise DemoFormatError(f"{src} lacks the column(s) {missing}; it has {ds.column_names}")
    out: list[_Traj] = []
    for row in ds:
        rews = np.asarray(row["rews"]) if "rews" in row else None
        out.append((np.asarray(row["obs"]), np.asarray(row["acts"]), rews, bool(row["terminal"])))
    return out


# --------------------------------------------------------------------------- slicing


def slice_demos(demos: Demos, n_segments: int, segment_len: int, seed: int = 0) -> Demos:
    """``n_segments`` random windows of ``segment_len`` steps, each its own episode.

    The paper trains BC on "several segments of length 60" rather than whole episodes;
    this cuts them. Windows are drawn uniformly over all positions in episodes long
    enough to hold one, without repeating a window. ``terminals`` stay True only where
    the original episode really terminated (the last step of a window that ends one).
    """
    if n_segments <= 0 or segment_len <= 0:
        raise ValueError(f"n_segments and segment_len must be positive, got {n_segments} and {segment_len}")
    starts = [s.start + k for s in demos.episodes() for k in range(s.stop - s.start - segment_len + 1)]
    if len(starts) < n_segments:
        longest = max(s.stop - s.start for s in demos.episodes())
        raise ValueError(
            f"cannot cut {n_segments} windows of {segment_len} steps: only {len(starts)} exist "
            f"(longest episode has {longest} steps)"
        )
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(np.asarray(starts), size=n_segments, replace=False))
    idx = (chosen[:, None] + np.arange(segment_len)[None, :]).reshape(-1)
    terminals = demos.terminals[idx].copy()
    # A terminal inside a window cannot happen (terminals end episodes); keep the check cheap.
    return Demos(
        obs=demos.obs[idx],
        actions=demos.actions[idx],
        rewards=demos.rewards[idx],
        terminals=terminals,
        episode_ends=np.arange(1, n_segments + 1, dtype=np.int64) * segment_len,
        meta=dict(
            demos.meta,
            sliced={"n_segments": n_segments, "segment_len": segment_len, "seed": seed, "starts": chosen.tolist()},
        ),
    )


demos_from_segments = slice_demos
