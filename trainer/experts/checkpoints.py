"""An expert training run's checkpoints: write them, find the newest complete one, and
load it to resume.

A checkpoint at N steps is ``expert_N_steps.zip`` (the model and its optimisers),
``expert_state_N_steps.json`` (the run's settings, wall time and commands at that point),
for PPO ``expert_vecnormalize_N_steps.pkl`` and for SAC/TD3
``expert_replay_buffer_N_steps.pkl`` (the newest checkpoint only); ``train_state.json``
repeats the newest state for people reading the directory. The best-evaluated model so
far is ``best_N_steps.zip`` (+ ``best_vecnormalize_N_steps.pkl``) with ``best.json``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, cast

from trainer.experts.hyperparameters import OFF_POLICY, algo_class, uses_vecnormalize

if TYPE_CHECKING:  # heavy imports stay out of module import time
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

TRAIN_STATE_FILE = "train_state.json"
BEST_META_FILE = "best.json"
_CKPT_RE = re.compile(r"^expert_(\d+)_steps\.zip$")
_STEP_FILE_RE = re.compile(r"^(?:tmp_)?(?:expert|best)_(?:[a-z_]+_)?(\d+)_steps\.(?:zip|pkl|json)$")


class Checkpoint(NamedTuple):
    """One complete checkpoint of an expert training run (see ``latest_checkpoint``)."""

    model: Path
    vecnormalize: Path | None  # PPO only
    timesteps: int
    replay_buffer: Path | None  # SAC/TD3, newest checkpoint only, unless the run keeps none
    state: dict[str, Any]  # the run's settings, wall time and commands at that point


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
        stats_file = ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl"
        stats: Path | None = None
        if state.get("normalize_obs", uses_vecnormalize(state.get("algo", "ppo"))):
            if not stats_file.is_file():  # written by an older preflab that saved the model first
                continue
            stats = stats_file
        buffer = ckpt_dir / f"expert_replay_buffer_{steps}_steps.pkl"
        return Checkpoint(model, stats, steps, buffer if buffer.is_file() else None, state)
    return None


def atomic_replace(path: Path, write: Callable[[Path], Any]) -> None:
    """``write(tmp)`` then rename tmp to ``path``: a kill mid-write never leaves a partial ``path``."""
    tmp = path.with_name("tmp_" + path.name)  # same suffix: SB3 appends .zip/.pkl otherwise
    write(tmp)
    tmp.replace(path)


def save_checkpoint(
    model: BaseAlgorithm, ckpt_dir: Path, state: dict[str, Any], keep: int, replay_buffer: bool = True
) -> None:
    steps = int(model.num_timesteps)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    full = dict(state, timesteps=steps)
    # The model goes last: latest_checkpoint() keys on it, so a kill anywhere before its
    # rename leaves the previous checkpoint as the latest complete one.
    vecnorm = model.get_vec_normalize_env()
    if vecnorm is not None:
        atomic_replace(ckpt_dir / f"expert_vecnormalize_{steps}_steps.pkl", lambda p: vecnorm.save(str(p)))
    if replay_buffer and getattr(model, "replay_buffer", None) is not None:
        off_policy = cast("OffPolicyAlgorithm", model)
        atomic_replace(ckpt_dir / f"expert_replay_buffer_{steps}_steps.pkl", off_policy.save_replay_buffer)
    # Per-checkpoint state (wall time so far, settings) so resuming from any checkpoint
    # is exact; train_state.json is the newest one, for people reading the directory.
    write_json(ckpt_dir / f"expert_state_{steps}_steps.json", full)
    atomic_replace(ckpt_dir / f"expert_{steps}_steps.zip", lambda p: model.save(str(p)))
    write_json(ckpt_dir / TRAIN_STATE_FILE, full)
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


def read_best(ckpt_dir: Path) -> dict[str, Any] | None:
    """``best.json`` of the run (timesteps, eval return) if its model file is there."""
    path = ckpt_dir / BEST_META_FILE
    if not path.is_file():
        return None
    best = json.loads(path.read_text())
    return best if (ckpt_dir / f"best_{int(best['timesteps'])}_steps.zip").is_file() else None


def save_best(model: BaseAlgorithm, ckpt_dir: Path, best: dict[str, Any]) -> None:
    steps = int(best["timesteps"])
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    atomic_replace(ckpt_dir / f"best_{steps}_steps.zip", lambda p: model.save(str(p)))
    vecnorm = model.get_vec_normalize_env()
    if vecnorm is not None:
        atomic_replace(ckpt_dir / f"best_vecnormalize_{steps}_steps.pkl", lambda p: vecnorm.save(str(p)))
    write_json(ckpt_dir / BEST_META_FILE, best)  # the commit point
    clear_best(ckpt_dir, keep=steps)


def clear_best(ckpt_dir: Path, keep: int | None = None) -> None:
    if not ckpt_dir.is_dir():
        return
    for p in ckpt_dir.iterdir():
        m = _STEP_FILE_RE.match(p.name)
        if m and p.name.startswith(("best_", "tmp_best_")) and int(m.group(1)) != keep:
            p.unlink(missing_ok=True)
    if keep is None:
        (ckpt_dir / BEST_META_FILE).unlink(missing_ok=True)


def write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def load_checkpoint(latest: Checkpoint, algo: str, params: dict[str, Any], venv: Any) -> tuple[BaseAlgorithm, int, str]:
    """The model of ``latest`` on ``venv`` (the training envs, wrapped in the checkpoint's
    observation statistics for PPO), ready to train on; for SAC/TD3 with its replay buffer.

    Returns (model, refill, note): ``refill`` is how many transitions SAC/TD3 must collect
    before updating again when the checkpoint holds no buffer (0 otherwise), ``note`` what
    was restored, for the log line.
    """
    if latest.vecnormalize is not None:
        from stable_baselines3.common.vec_env import VecNormalize

        venv = VecNormalize.load(str(latest.vecnormalize), venv)
        venv.training, venv.norm_reward = True, True
    model = algo_class(algo).load(str(latest.model), env=venv, device="cpu")
    refill, note = 0, ""
    if algo in OFF_POLICY:
        off_policy = cast("OffPolicyAlgorithm", model)
        off_policy.gradient_steps = params.get("gradient_steps", 1)  # a refill may have saved 0
        if latest.replay_buffer is not None:
            off_policy.load_replay_buffer(latest.replay_buffer)
            note = f", replay buffer of {cast(Any, off_policy.replay_buffer).size():,d} transitions"
        else:
            refill = min(max(int(params.get("learning_starts", 100)), int(params.get("batch_size", 256))),
                         int(params.get("buffer_size", 1_000_000)))  # fmt: skip
            note = f", no replay buffer: collecting {refill:,d} steps with the current policy before updates resume"
    return model, refill, note
