"""A cell on disk: what defines its run (the settings its directory's name hashes), where
that directory is, and what is there: finished, missing its policy choice, resumable."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

from app.contract.settings import LearningSettings
from trainer.bench.crowd import CROWDS
from trainer.bench.grid import Cell, GridSpec
from trainer.bench.methods import BASELINES, METHODS, REGIMES, TEACHERS, uses_labels
from trainer.bench.timing import TIMING_FILE
from trainer.loop.pick import selection_missing
from trainer.loop.rundir import STATE_FILE, config_identity


def _settings_hash(data: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:8]


def cell_settings(spec: GridSpec, cell: Cell) -> dict[str, Any]:
    """What defines a cell's run (the directory hash covers exactly this)."""
    if cell.method == "imitation":
        return {
            "kind": "imitation",
            "env_id": cell.env_id,
            "teacher": TEACHERS[cell.teacher][0],
            "teacher_params": TEACHERS[cell.teacher][1],
            "labels": cell.labels,
            "steps": spec.steps,
            "rounds": spec.rounds,
            "seed": cell.seed,
            "eval_episodes": spec.eval_episodes,
        }
    if METHODS[cell.method][0] in BASELINES:
        return {"kind": "sb3_ppo", "config": asdict(baseline_config(spec, cell))}
    config = config_identity({**spec.run_config(cell).dump(), **spec.retired_settings(cell)})
    if spec.path == "product" and uses_labels(cell.method):
        product = {"kind": "product", "config": config, "pace": spec.teacher_pace}
        if cell.teacher in CROWDS:
            product["crowd"] = cell.teacher
        return product
    return {"kind": "run", "config": config}


def baseline_config(spec: GridSpec, cell: Cell) -> Any:
    """A plain SB3 PPO cell's settings (``trainer.bench.baseline_ppo``): from scratch, or from a
    clone of the cell's demo regime."""
    from trainer.bench.baseline_ppo import BaselineConfig

    regime = REGIMES.get(cell.regime, {})
    return BaselineConfig(
        env_id=cell.env_id, seed=cell.seed, steps=spec.steps, rounds=spec.rounds, eval_episodes=spec.eval_episodes,
        from_clone=METHODS[cell.method][0] == "sb3_ppo_bc", demo_episodes=regime.get("demo_episodes", 0),
        n_demo_segments=regime.get("n_demo_segments", 0), demo_segment_len=regime.get("demo_segment_len", 60),
    )  # fmt: skip


def cell_dir(root: Path, spec: GridSpec, cell: Cell) -> Path:
    settings = cell_settings(spec, cell)
    name = f"seed{cell.seed}-{_settings_hash(settings)}"
    return root / "runs" / cell.env_id / cell.method / cell.regime / cell.teacher / f"L{cell.labels}" / name


def is_complete(directory: Path, rounds: int, method: str) -> bool:
    state_path = directory / STATE_FILE
    if not state_path.exists():
        return False
    try:
        state = json.loads(state_path.read_text())
    except (OSError, ValueError):
        return False
    if method == "imitation":
        return bool(state.get("done"))
    want = 0 if METHODS[method][0] == "bc_only" else rounds
    return int(state.get("completed_round", -1)) >= want


def needs_selection(directory: Path, method: str, rounds: int) -> bool:
    """A finished preference run without its learned-reward policy choice, whose
    checkpoints are here to make it (results from git have none: they stay without)."""
    if method == "imitation" or METHODS[method][0] not in ("bc_pref", "pref_only"):
        return False
    if not (directory / "checkpoints" / f"round_{rounds:03d}" / "reward_model" / "reward_model.json").exists():
        return False
    return selection_missing(directory, LearningSettings(rounds=rounds, **METHODS[method][1]))


def resumable(directory: Path) -> bool:
    """A partial ``trainer.run`` directory whose last complete round's policy is on disk."""
    state_path = directory / STATE_FILE
    if not state_path.exists():
        return True  # nothing to resume: a fresh start
    try:
        done = int(json.loads(state_path.read_text())["completed_round"])
    except (OSError, ValueError, KeyError):
        return False
    return (directory / "checkpoints" / f"round_{done:03d}" / "policy.zip").exists()


def clear_run_files(directory: Path) -> None:
    """Everything a run wrote, so that it starts again from nothing (cell.json and the
    log stay)."""
    for child in directory.iterdir():
        if child.name in ("cell.json", "run.log", "cell.lock", TIMING_FILE):
            continue
        if child.is_dir():
            shutil.rmtree(child)
        else:
            child.unlink()


def describe_cell(cell: Cell) -> str:
    parts = [cell.method, cell.regime if cell.regime != "none" else "", cell.teacher if cell.teacher != "none" else ""]
    labels = f"{cell.labels} labels" if cell.labels else ""
    return " ".join(p for p in [*parts, labels, f"seed {cell.seed}"] if p)
