"""Experts: train an SB3 policy on an env's true reward, checkpoint and resume the run, load it to act.

The expert exists to make demonstrations for BC (``trainer.demos`` collects them). It is
saved as a directory::

    model.zip          the SB3 model (PPO, SAC or TD3; expert.json says which)
    vecnormalize.pkl   PPO only: the observation statistics the policy was trained with
    expert.json        provenance: algo, env id, steps, seed, eval return, wall time, command
    train_log.csv      the periodic evaluations during training (steps, wall_s, returns)

PPO experts are trained with observation normalisation (``VecNormalize``); SAC and TD3
experts on raw observations, as rl-baselines3-zoo trains them on MuJoCo.
``load_expert`` hides the difference: it always returns something with
``normalize_obs``. Training writes checkpoints (model, statistics, for SAC/TD3 the
replay buffer, and the run's state) to a separate directory so that a long run
(Humanoid takes days here) can be stopped and resumed. None of these files names a
preflab module (the JSON files hold settings; the .zip/.pkl files are SB3's), so they
load whichever module the code lives in.
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import json
import platform
import re
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:  # heavy imports stay out of module import time
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
EXPERT_META_FILE = "expert.json"
TRAIN_STATE_FILE = "train_state.json"
TRAIN_LOG_FILE = "train_log.csv"
BEST_META_FILE = "best.json"
ASSETS_DIR = Path(__file__).resolve().parent / "assets"
_CKPT_RE = re.compile(r"^expert_(\d+)_steps\.zip$")
_STEP_FILE_RE = re.compile(r"^(?:tmp_)?(?:expert|best)_(?:[a-z_]+_)?(\d+)_steps\.(?:zip|pkl|json)$")

Log = Callable[[str], None]

ALGOS = ("ppo", "sac", "td3")
OFF_POLICY = frozenset({"sac", "td3"})
# The algorithm `preflab expert train` uses when --algo is not given. Humanoid: PPO
# needs tens of millions of steps (zoo/SB3 report ~700 at 1M), SAC reaches ~6,000 at 2M.
DEFAULT_ALGO: dict[str, str] = {"Humanoid-v5": "sac"}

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
# SAC on MuJoCo: rl-baselines3-zoo's hyperparams/sac.yml "mujoco-defaults" entry, which
# its Humanoid-v3 entry uses (with n_timesteps 2e6): SB3's SAC defaults with
# learning_starts 10000, no observation or reward normalisation. Written out in full so
# that expert.json records every value.
_MUJOCO_SAC: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 1_000_000,
    "learning_starts": 10_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
    "target_update_interval": 1,
    "policy_kwargs": {"net_arch": [256, 256]},
}
# TD3 on MuJoCo: rl-baselines3-zoo's hyperparams/td3.yml "mujoco-defaults" (Humanoid
# shares it, n_timesteps 2e6): Gaussian action noise 0.1, lr 1e-3, batch 256, 400x300
# nets, one gradient step per env step, learning_starts 10000; the rest SB3's TD3
# defaults (buffer 1e6, tau 0.005, gamma 0.99, policy delay 2, target noise 0.2 clip 0.5).
# ``action_noise_std`` is preflab's key for the NormalActionNoise sigma (actions in [-1, 1]).
_MUJOCO_TD3: dict[str, Any] = {
    "learning_rate": 1e-3,
    "buffer_size": 1_000_000,
    "learning_starts": 10_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_delay": 2,
    "target_policy_noise": 0.2,
    "target_noise_clip": 0.5,
    "action_noise_std": 0.1,
    "policy_kwargs": {"net_arch": [400, 300]},
}
PPO_HYPERPARAMS: dict[str, dict[str, Any]] = {"Hopper-v5": _HOPPER_PPO}
HYPERPARAMS: dict[str, dict[str, dict[str, Any]]] = {"ppo": PPO_HYPERPARAMS, "sac": {}, "td3": {}}
_ALGO_DEFAULTS: dict[str, dict[str, Any]] = {"ppo": _DEFAULT_PPO, "sac": _MUJOCO_SAC, "td3": _MUJOCO_TD3}
# Settings that are preflab's, not the SB3 constructor's.
_PREFLAB_KEYS: dict[str, set[str]] = {"ppo": set(), "sac": set(), "td3": {"action_noise_std"}}


def default_algo(env_id: str) -> str:
    """The algorithm ``train_expert`` uses for ``env_id`` when none is given."""
    return DEFAULT_ALGO.get(env_id, "ppo")


def check_algo(algo: str) -> str:
    """``algo`` lower-cased if preflab can train it; ValueError saying what is, otherwise."""
    name = str(algo).lower()
    if name not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; use one of {', '.join(ALGOS)}")
    return name


def default_hyperparams(env_id: str, algo: str | None = None) -> dict[str, Any]:
    """The keyword arguments ``train_expert`` uses for ``algo`` on ``env_id`` (a fresh copy)."""
    algo = check_algo(algo or default_algo(env_id))
    return json.loads(json.dumps(HYPERPARAMS[algo].get(env_id, _ALGO_DEFAULTS[algo])))


def uses_vecnormalize(algo: str) -> bool:
    """PPO experts normalise observations with VecNormalize; SAC/TD3 ones see raw observations."""
    return algo == "ppo"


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


# --------------------------------------------------------------------------- training


@dataclass
class ExpertResult:
    """What ``train_expert`` produced: where it is and how good it is."""

    out_dir: Path
    timesteps: int  # steps the saved policy had trained for (the best one's, when the best is kept)
    mean_return: float
    std_return: float
    wall_time_s: float
    algo: str = "ppo"
    trained_timesteps: int = 0  # steps the run trained for in all


class Checkpoint(NamedTuple):
    """One complete checkpoint of an expert training run (see ``latest_checkpoint``)."""

    model: Path
    vecnormalize: Path | None  # PPO only
    timesteps: int
    replay_buffer: Path | None  # SAC/TD3, newest checkpoint only, unless the run keeps none
    state: dict[str, Any]  # the run's settings, wall time and commands at that point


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


class _StopRequested(Exception):
    """Raised inside SB3's ``learn`` at a safe point once SIGTERM/SIGINT asked the run to stop."""


class _StopFlag:
    requested: str | None = None  # the signal's name


def _algo_class(algo: str) -> type[BaseAlgorithm]:
    from stable_baselines3 import PPO, SAC, TD3

    return {"ppo": PPO, "sac": SAC, "td3": TD3}[check_algo(algo)]


def _float32_observations(env: Any) -> Any:
    """MuJoCo observations are float64, but SB3 networks compute in float32 anyway; a
    float32 replay buffer is half the size (Humanoid, 1M transitions: 2.9 GB, not 5.7)."""
    import gymnasium as gym

    space = env.observation_space
    if space.dtype == np.float32:
        return env
    box = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    return gym.wrappers.TransformObservation(env, lambda obs: np.asarray(obs, dtype=np.float32), box)


def _make_vec_env(env_id: str, seed: int, n_envs: int, algo: str = "ppo"):
    from stable_baselines3.common.env_util import make_vec_env

    # make_vec_env wraps each env in Monitor first (inside VecNormalize and the dtype
    # wrapper), so the episode returns SB3 logs are the true, unnormalised ones.
    wrapper = _float32_observations if algo in OFF_POLICY else None
    return make_vec_env(env_id, n_envs=n_envs, seed=seed, wrapper_class=wrapper)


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


def check_settings(algo: str, params: dict[str, Any]) -> None:
    """ValueError naming any key of ``params`` that ``algo`` does not take."""
    cls = _algo_class(algo)
    fixed = {"self", "policy", "env", "seed", "device", "verbose", "_init_setup_model", "action_noise"}
    known = (set(inspect.signature(cls.__init__).parameters) - fixed) | _PREFLAB_KEYS[algo]
    unknown = sorted(set(params) - known)
    if unknown:
        raise ValueError(
            f"{algo.upper()} has no setting {', '.join(map(repr, unknown))}; its settings: {', '.join(sorted(known))}"
        )


def _build_model(algo: str, params: dict[str, Any], venv: Any, seed: int) -> BaseAlgorithm:
    check_settings(algo, params)
    kwargs = {k: v for k, v in params.items() if k not in _PREFLAB_KEYS[algo]}
    kwargs["policy_kwargs"] = _resolve_policy_kwargs(kwargs.get("policy_kwargs") or {})
    if isinstance(kwargs.get("train_freq"), list):  # JSON has no tuples: [1, "episode"]
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        n, std = venv.action_space.shape[0], float(params.get("action_noise_std", 0.1))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n)) if std > 0 else None
    try:
        return _algo_class(algo)("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
    except (TypeError, ValueError, AssertionError) as exc:
        raise ValueError(f"cannot build {algo.upper()} with these settings: {exc}") from exc


def _checkpoint_state(ckpt_dir: Path, steps: int) -> dict[str, Any]:
    path = ckpt_dir / f"expert_state_{steps}_steps.json"
    if not path.is_file():  # checkpoints written before per-checkpoint state
        path = ckpt_dir / TRAIN_STATE_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def latest_checkpoint(checkpoint_dir: str | Path) -> Checkpoint | None:
    """The newest complete checkpoint in ``checkpoint_dir``, or None.

    A checkpoint at N steps is ``expert_N_steps.zip`` (the model), ``expert_state_N_steps.json``,
    for PPO ``expert_vecnormalize_N_steps.pkl`` and for SAC/TD3 ``expert_replay_buffer_N_steps.pkl``
    (the newest checkpoint only). Each file is written under a temporary name and renamed;
    the model is renamed last, so a model file means its checkpoint is complete.
    """
    ckpt_dir = Path(checkpoint_dir)
    if not ckpt_dir.is_dir():
        return None
    models = sorted(((int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name))), reverse=True)
    for steps, model in models:
        state = _checkpoint_state(ckpt_dir, steps)
        stats: Path | None = ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl"
        if state.get("normalize_obs", uses_vecnormalize(state.get("algo", "ppo"))):
            if not stats.is_file():  # written by an older preflab that saved the model first
                continue
        else:
            stats = None
        buffer = ckpt_dir / f"expert_replay_buffer_{steps}_steps.pkl"
        return Checkpoint(model, stats, steps, buffer if buffer.is_file() else None, state)
    return None


def _atomic(path: Path, write: Callable[[Path], Any]) -> None:
    """``write(tmp)`` then rename tmp to ``path``: a kill mid-write never leaves a partial ``path``."""
    tmp = path.with_name("tmp_" + path.name)  # same suffix: SB3 appends .zip/.pkl otherwise
    write(tmp)
    tmp.replace(path)


def _save_checkpoint(
    model: BaseAlgorithm, ckpt_dir: Path, state: dict[str, Any], keep: int, replay_buffer: bool = True
) -> None:
    steps = int(model.num_timesteps)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    full = dict(state, timesteps=steps)
    # The model goes last: latest_checkpoint() keys on it, so a kill anywhere before its
    # rename leaves the previous checkpoint as the latest complete one.
    vecnorm = model.get_vec_normalize_env()
    if vecnorm is not None:
        _atomic(ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl", lambda p: vecnorm.save(str(p)))
    if replay_buffer and getattr(model, "replay_buffer", None) is not None:
        _atomic(ckpt_dir / f"expert_replay_buffer_{steps}_steps.pkl", model.save_replay_buffer)
    # Per-checkpoint state (wall time so far, settings) so resuming from any checkpoint
    # is exact; train_state.json is the newest one, for people reading the directory.
    _write_json(ckpt_dir / f"expert_state_{steps}_steps.json", full)
    _atomic(ckpt_dir / f"expert_{steps}_steps.zip", lambda p: model.save(str(p)))
    _write_json(ckpt_dir / TRAIN_STATE_FILE, full)
    _prune_checkpoints(ckpt_dir, steps, keep)


def _prune_checkpoints(ckpt_dir: Path, newest: int, keep: int) -> None:
    """Keep the newest ``keep`` checkpoints (a Humanoid run writes hundreds otherwise) and
    only the newest replay buffer (gigabytes each); drop leftovers of interrupted writes."""
    models = sorted(int(m.group(1)) for p in ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name)))
    kept = set(models[-max(1, keep) :]) | {newest}
    for p in ckpt_dir.iterdir():
        m = _STEP_FILE_RE.match(p.name)
        if m is None or p.name.startswith(("best_", "tmp_best_")):
            continue
        steps = int(m.group(1))
        if p.name.startswith("tmp_") or steps not in kept or ("_replay_buffer_" in p.name and steps != newest):
            p.unlink(missing_ok=True)


def _read_best(ckpt_dir: Path) -> dict[str, Any] | None:
    """``best.json`` of the run (timesteps, eval return) if its model file is there."""
    path = ckpt_dir / BEST_META_FILE
    if not path.is_file():
        return None
    best = json.loads(path.read_text())
    return best if (ckpt_dir / f"best_{int(best['timesteps'])}_steps.zip").is_file() else None


def _save_best(model: BaseAlgorithm, ckpt_dir: Path, best: dict[str, Any]) -> None:
    steps = int(best["timesteps"])
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    _atomic(ckpt_dir / f"best_{steps}_steps.zip", lambda p: model.save(str(p)))
    vecnorm = model.get_vec_normalize_env()
    if vecnorm is not None:
        _atomic(ckpt_dir / f"best_vecnormalize_{steps}_steps.pkl", lambda p: vecnorm.save(str(p)))
    _write_json(ckpt_dir / BEST_META_FILE, best)  # the commit point
    _clear_best(ckpt_dir, keep=steps)


def _clear_best(ckpt_dir: Path, keep: int | None = None) -> None:
    if not ckpt_dir.is_dir():
        return
    for p in ckpt_dir.iterdir():
        m = _STEP_FILE_RE.match(p.name)
        if m and p.name.startswith(("best_", "tmp_best_")) and int(m.group(1)) != keep:
            p.unlink(missing_ok=True)
    if keep is None:
        (ckpt_dir / BEST_META_FILE).unlink(missing_ok=True)


_LOG_COLUMNS = [
    "steps",
    "wall_s",
    "eval_return_mean",
    "eval_return_std",
    "eval_length_mean",
    "train_return_mean",
    "steps_per_s",
]


def _start_train_log(path: Path, resumed_steps: int | None) -> None:
    """A fresh run starts ``train_log.csv`` anew; a resumed one keeps the rows up to its
    checkpoint (the training after it is done again)."""
    rows: list[dict[str, str]] = []
    if resumed_steps is not None and path.is_file():
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                with contextlib.suppress(TypeError, ValueError):
                    if int(row["steps"]) <= resumed_steps:
                        rows.append(row)

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, _LOG_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic(path, write)


def _append_train_log(path: Path, row: dict[str, Any]) -> None:
    with path.open("a", newline="") as f:
        csv.DictWriter(f, _LOG_COLUMNS, extrasaction="ignore").writerow(row)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def _load_policy(algo: str, model_path: Path, vecnorm_path: Path | None, env_id: str) -> tuple[BaseAlgorithm, Any]:
    """A saved model for acting (not training) and its frozen observation normaliser."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    # A SAC/TD3 model would allocate its full replay buffer on load; acting needs none.
    extra = {"buffer_size": 1} if algo in OFF_POLICY else {}
    model = _algo_class(algo).load(str(model_path), device="cpu", **extra)
    if vecnorm_path is None:
        return model, IdentityObsNormalizer()
    import gymnasium as gym

    venv = VecNormalize.load(str(vecnorm_path), DummyVecEnv([lambda: gym.make(env_id)]))
    venv.training = False
    venv.norm_reward = False
    return model, venv


def train_expert(
    env_id: str,
    out_dir: str | Path,
    total_timesteps: int,
    seed: int = 0,
    algo: str | None = None,
    *,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 50_000,
    keep_checkpoints: int = 3,
    resume: bool = False,
    n_envs: int = 1,
    hyperparams: dict[str, Any] | None = None,
    eval_episodes: int = 10,
    eval_every: int = 25_000,
    eval_every_episodes: int = 5,
    final_model: str | None = None,
    replay_buffer_checkpoints: bool = True,
    log_every: int = 10_000,
    log: Log = print,
    command: str | None = None,
) -> ExpertResult:
    """Train an expert with ``algo`` (ppo, sac, td3; default per env) on ``env_id``'s true
    reward and save it to ``out_dir``.

    ``hyperparams`` override the per-env defaults key by key (``default_hyperparams``).
    Checkpoints go to ``checkpoint_dir`` (default ``out_dir/checkpoints``; keep them out of
    anything you ship) every ``checkpoint_every`` steps and when SIGTERM or SIGINT asks the
    run to stop (the process then raises KeyboardInterrupt). For SAC/TD3 the newest
    checkpoint also holds the replay buffer unless ``replay_buffer_checkpoints`` is False.
    With ``resume=True`` training continues from the newest checkpoint there, with the
    algorithm and settings it was started with, up to ``total_timesteps`` in all.

    Every ``eval_every`` steps (0: never) the policy plays ``eval_every_episodes``
    deterministic episodes (the same seeds each time); the row goes to
    ``out_dir/train_log.csv`` and the best model so far is kept in the checkpoint dir.
    ``final_model`` picks what becomes the expert: "best" (default for SAC/TD3) or
    "last" (default for PPO). The expert is then evaluated on ``eval_episodes`` fresh
    episodes for ``expert.json``.
    """
    if total_timesteps <= 0:
        raise ValueError(f"total_timesteps must be positive, got {total_timesteps}")
    if algo is not None:
        algo = check_algo(algo)
    if final_model not in (None, "best", "last"):
        raise ValueError(f"final_model must be 'best' or 'last', got {final_model!r}")
    if eval_every < 0 or eval_every_episodes <= 0 or checkpoint_every <= 0:
        raise ValueError("eval_every must be >= 0, eval_every_episodes and checkpoint_every > 0")
    import torch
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
    refill = 0  # transitions to collect before SAC/TD3 trains again (resumed without a buffer)
    if latest is not None:
        state = latest.state
        if state.get("env_id", env_id) != env_id:
            raise ValueError(f"checkpoints in {ckpt_dir} are for {state['env_id']!r}, not {env_id!r}")
        run_algo = check_algo(state.get("algo", "ppo"))
        if algo is not None and algo != run_algo:
            raise ValueError(
                f"checkpoints in {ckpt_dir} were trained with {run_algo}, not {algo}; "
                f"resume with --algo {run_algo} (or leave --algo out), or start a new run in another checkpoint dir"
            )
        algo = run_algo
        seed = int(state.get("seed", seed))
        n_envs = int(state.get("n_envs", n_envs))
        params = state.get("hyperparams") or default_hyperparams(env_id, algo)
        prior_wall = float(state.get("wall_time_s", 0.0))
        prior_commands = list(state.get("commands") or ([state["command"]] if "command" in state else []))
        done_steps = latest.timesteps
        venv = _make_vec_env(env_id, seed + done_steps, n_envs, algo)
        if latest.vecnormalize is not None:
            venv = VecNormalize.load(str(latest.vecnormalize), venv)
            venv.training, venv.norm_reward = True, True
        model = _algo_class(algo).load(str(latest.model), env=venv, device="cpu")
        note = ""
        if algo in OFF_POLICY:
            model.gradient_steps = params.get("gradient_steps", 1)  # a refill may have saved 0
            if latest.replay_buffer is not None:
                model.load_replay_buffer(latest.replay_buffer)
                note = f", replay buffer of {model.replay_buffer.size():,d} transitions"
            else:
                refill = min(max(int(params.get("learning_starts", 100)), int(params.get("batch_size", 256))),
                             int(params.get("buffer_size", 1_000_000)))  # fmt: skip
                note = f", no replay buffer: collecting {refill:,d} steps with the current policy before updates resume"
        log(
            f"resuming {env_id} from {latest.model.name} ({algo.upper()}, {done_steps} steps, {prior_wall:.0f} s so far{note})"
        )
    else:
        algo = algo or default_algo(env_id)
        params = default_hyperparams(env_id, algo)
        params.update(json.loads(json.dumps(hyperparams or {})))
        venv = _make_vec_env(env_id, seed, n_envs, algo)
        if uses_vecnormalize(algo):
            venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=params.get("gamma", 0.99))
        model = _build_model(algo, params, venv, seed)
        done_steps = 0
        _clear_best(ckpt_dir)  # a new run's best starts from nothing
    off_policy = algo in OFF_POLICY
    keep_buffer = off_policy and replay_buffer_checkpoints
    rule = final_model or ("best" if off_policy else "last")
    state = {
        "env_id": env_id,
        "algo": algo,
        "normalize_obs": uses_vecnormalize(algo),
        "seed": seed,
        "n_envs": n_envs,
        "hyperparams": params,
        "total_timesteps": total_timesteps,
        "replay_buffer_checkpoints": keep_buffer,
        "command": command,
        "commands": [*prior_commands, command],  # every invocation that trained this run
    }
    eval_seed = seed + 2_000_000  # the same episodes at every periodic evaluation
    log_path = out_dir / TRAIN_LOG_FILE
    _start_train_log(log_path, done_steps if latest is not None else None)
    best = _read_best(ckpt_dir)
    remaining = total_timesteps - int(model.num_timesteps)
    t0 = time.monotonic()
    stop = _StopFlag()

    def wall() -> float:
        return prior_wall + time.monotonic() - t0

    def normalizer() -> Any:
        return model.get_vec_normalize_env() or IdentityObsNormalizer()

    def checkpoint() -> None:
        _save_checkpoint(model, ckpt_dir, dict(state, wall_time_s=wall()), keep_checkpoints, keep_buffer)

    def periodic_eval(steps: int, rate: float | None) -> None:
        nonlocal best
        returns, lengths = evaluate_policy(model, normalizer(), env_id, eval_every_episodes, seed=eval_seed)
        mean, std = float(np.mean(returns)), float(np.std(returns))
        train_eps = [e["r"] for e in model.ep_info_buffer or []]
        _append_train_log(log_path, {
            "steps": steps, "wall_s": round(wall(), 1), "eval_return_mean": round(mean, 2), "eval_return_std": round(std, 2),
            "eval_length_mean": round(float(np.mean(lengths)), 1),
            "train_return_mean": round(float(np.mean(train_eps)), 2) if train_eps else "",
            "steps_per_s": round(rate, 1) if rate else "",
        })  # fmt: skip
        is_best = best is None or mean > float(best["eval_return_mean"])
        if is_best:
            best = {
                "timesteps": steps,
                "eval_return_mean": mean,
                "eval_return_std": std,
                "episodes": eval_every_episodes,
            }
            _save_best(model, ckpt_dir, best)
        log(
            f"eval at {steps:,d} steps: return {mean:.1f} ± {std:.1f} over {eval_every_episodes} episodes{'  (best so far)' if is_best else ''}"
        )

    class _Schedule(BaseCallback):
        """Progress lines, periodic evaluations, checkpoints, and stopping on a signal.

        All of it happens at the start of a rollout: after the previous steps were stored
        and trained on, so a checkpoint's step count, model and replay buffer agree.
        For SAC/TD3 (train_freq 1) that is every step; for PPO every n_steps.
        """

        def __init__(self) -> None:
            super().__init__()
            self._last_log = self._last_ckpt = self._last_eval = done_steps
            self._t_eval, self._n_eval = time.monotonic(), done_steps
            self._t_log, self._n_log = time.monotonic(), done_steps

        def _on_rollout_start(self) -> None:
            if stop.requested:
                raise _StopRequested(stop.requested)
            n = self.model.num_timesteps
            if refill and self.model.gradient_steps == 0 and self.model.replay_buffer.size() >= refill:
                self.model.gradient_steps = params.get("gradient_steps", 1)
                log(f"replay buffer refilled ({refill:,d} transitions) at {n:,d} steps; updates resume")
            if n // log_every > self._last_log // log_every:
                now = time.monotonic()
                rate = (n - self._n_log) / max(now - self._t_log, 1e-9)
                eps = [e["r"] for e in self.model.ep_info_buffer]
                ret = (
                    f"mean return {np.mean(eps):8.1f} (last {len(eps)} episodes)" if eps else "no episode finished yet"
                )
                eta = (total_timesteps - n) / max(rate, 1e-9)
                log(f"{n:>9,d}/{total_timesteps:,d} steps  {rate:6.0f} steps/s  {ret}  eta {eta / 60:5.1f} min")
                self._last_log, self._t_log, self._n_log = n, now, n
            if eval_every and n // eval_every > self._last_eval // eval_every:
                now = time.monotonic()
                periodic_eval(n, (n - self._n_eval) / max(now - self._t_eval, 1e-9))
                self._last_eval = self._n_eval = n
                self._t_eval = time.monotonic()  # the rate excludes evaluation time
            if n // checkpoint_every > self._last_ckpt // checkpoint_every:
                checkpoint()
                self._last_ckpt = n

        def _on_step(self) -> bool:
            if stop.requested and not off_policy:
                raise _StopRequested(stop.requested)  # PPO: drop the partial rollout, as a checkpoint would
            return True

    schedule = _Schedule()
    try:
        with _graceful_stop(stop):
            if remaining > 0:
                log(f"training {algo.upper()} on {env_id}: {remaining:,d} steps to go, checkpoints in {ckpt_dir}")
                if refill:
                    model.gradient_steps = 0
                model.learn(total_timesteps=remaining, callback=schedule, reset_num_timesteps=False)
                if refill and model.gradient_steps == 0:
                    model.gradient_steps = params.get("gradient_steps", 1)
                checkpoint()
            steps = int(model.num_timesteps)
            if eval_every and (best is None or steps != schedule._last_eval):
                periodic_eval(steps, None)  # the final model is a candidate like the others
    except _StopRequested as exc:
        if refill and model.gradient_steps == 0:
            model.gradient_steps = params.get("gradient_steps", 1)
        checkpoint()
        log(f"interrupted ({exc}) at {model.num_timesteps:,d} steps; checkpoint saved, continue with --resume")
        raise KeyboardInterrupt from None
    train_wall = wall()

    out_dir.mkdir(parents=True, exist_ok=True)
    trained = int(model.num_timesteps)
    best = _read_best(ckpt_dir)
    use_best = rule == "best" and best is not None and int(best["timesteps"]) != trained
    if rule == "best" and best is None:
        log("no periodic evaluation to pick the best model from (eval_every 0): the expert is the last model")
    if use_best:
        steps = int(best["timesteps"])
        _atomic(out_dir / MODEL_FILE, lambda p: shutil.copyfile(ckpt_dir / f"best_{steps}_steps.zip", p))
        if uses_vecnormalize(algo):
            _atomic(
                out_dir / VECNORM_FILE, lambda p: shutil.copyfile(ckpt_dir / f"best_vecnormalize_{steps}_steps.pkl", p)
            )
        expert, expert_norm = _load_policy(
            algo, out_dir / MODEL_FILE, out_dir / VECNORM_FILE if uses_vecnormalize(algo) else None, env_id
        )
    else:
        steps = trained
        _atomic(out_dir / MODEL_FILE, lambda p: model.save(str(p)))
        vecnorm = model.get_vec_normalize_env()
        if vecnorm is not None:
            _atomic(out_dir / VECNORM_FILE, lambda p: vecnorm.save(str(p)))
        expert, expert_norm = model, normalizer()
    if not uses_vecnormalize(algo):
        (out_dir / VECNORM_FILE).unlink(missing_ok=True)  # left by an earlier PPO expert in this dir

    returns, lengths = evaluate_policy(expert, expert_norm, env_id, eval_episodes, seed=seed + 1_000_000)
    meta = {
        "env_id": env_id,
        "algo": algo,
        "normalize_obs": uses_vecnormalize(algo),
        "timesteps": steps,
        "trained_timesteps": trained,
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
        "selection": {
            "rule": rule if best is not None else "last",
            "timesteps": steps,
            "periodic_eval": {
                "every": eval_every,
                "episodes": eval_every_episodes,
                "seed": eval_seed,
                "deterministic": True,
            },
            "best": best,
        },
        "train_log": TRAIN_LOG_FILE,
        "wall_time_s": round(train_wall, 1),
        "command": command,
        "commands": state["commands"],
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
    }
    _write_json(out_dir / EXPERT_META_FILE, meta)
    picked = (
        f"the best model (at {steps:,d} of {trained:,d} steps)" if use_best else f"the last model ({trained:,d} steps)"
    )
    log(
        f"{algo.upper()} expert saved to {out_dir}: {picked}, eval return "
        f"{meta['eval']['mean_return']:.1f} ± {meta['eval']['std_return']:.1f} over {eval_episodes} episodes, "
        f"{train_wall / 60:.1f} min"
    )
    return ExpertResult(
        out_dir, steps, meta["eval"]["mean_return"], meta["eval"]["std_return"], train_wall, algo, trained
    )


@contextlib.contextmanager
def _graceful_stop(flag: _StopFlag) -> Iterator[_StopFlag]:
    """SIGTERM (``kill``, a container stop) and SIGINT (Ctrl-C) ask training to stop.

    The training callback stops it at its next safe point and a checkpoint is written
    (signals during a checkpoint write just wait for it). A second signal stops at once
    (KeyboardInterrupt) without a new checkpoint; the previous one stays loadable.
    """
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: Any) -> None:
        if flag.requested is not None:
            raise KeyboardInterrupt
        flag.requested = signal.Signals(signum).name

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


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
    return _load_policy(algo, expert_dir / MODEL_FILE, vecnorm, meta["env_id"])


def _run_episodes(
    model: BaseAlgorithm,
    vecnorm: Any,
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
