"""From the cells' files to the grid's tables: every round of every cell with its
normalised return (``rounds.csv``) and one row per method × regime × teacher × label
budget over its finished seeds (``summary.csv``), read back as :class:`GridData`.

Returns are normalised as (R − R_random) / (R_expert − R_random), with the bundled
expert's demo return as 1.0 and uniformly random actions (same evaluation episodes) as 0
(:func:`reference`, measured once per results directory).
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.bench.cells import cell_dir, is_complete
from trainer.bench.grid import Cell, GridSpec
from trainer.bench.methods import uses_labels
from trainer.bench.stats import mean_of, std_of, to_float
from trainer.bench.timing import cpu_seconds
from trainer.loop.evaluation import EVAL_SEED, normalized_return
from trainer.loop.rundir import METRIC_FIELDS, SELECTION_FILE

ROUND_FIELDS = ["env_id", "method", "regime", "teacher", "label_budget", "seed", "cell"] + METRIC_FIELDS
SUMMARY_FIELDS = [
    "env_id", "method", "regime", "teacher", "label_budget", "seeds", "rounds_done",
    "start_norm_mean", "final_norm_mean", "final_norm_std", "best_norm_mean", "final_return_mean",
    "worst_vs_start_mean", "rounds_below_start_mean", "labels_to_0.8", "reached_0.8",
    "final_corr_mean", "wall_time_s_mean", "cpu_time_s_mean", "selected_norm_mean", "selected_rounds",
    "ref_cpu_time_s_mean", "ref_cpu_seeds", "late_norm_mean", "ppo_picked_norm_mean", "ppo_picked_seeds",
    "ppo_picked_rounds",
]  # fmt: skip


def reference(root: Path, spec: GridSpec) -> dict[str, Any]:
    """Expert and random returns for the grid's env (measured once, saved)."""
    path = root / "reference.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("env_id") == spec.env_id and saved.get("eval_episodes") == spec.eval_episodes:
            return saved
    from trainer.loop.start import reference_returns

    expert, rand = reference_returns(LearningSettings(env_id=spec.env_id, eval_episodes=spec.eval_episodes))
    data = {
        "env_id": spec.env_id,
        "eval_episodes": spec.eval_episodes,
        "eval_seed": EVAL_SEED,
        "expert_return": expert,
        "random_return": rand,
    }
    root.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))
    return data


def read_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file a cell wrote; none where it wrote no such file."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@dataclass
class GridData:
    spec: GridSpec
    ref: dict[str, Any]
    rows: list[dict[str, Any]]  # every round of every finished-or-partial cell
    summary: list[dict[str, Any]]
    cells: dict[Cell, Path]
    complete: dict[Cell, bool]


def aggregate(spec: GridSpec, root: Path) -> GridData:
    """Read every cell's metrics, normalise, summarise; write rounds.csv and summary.csv."""
    ref = reference(root, spec)
    rows, cells, complete = _read_rounds(spec, root, ref["expert_return"], ref["random_return"])
    with (root / "rounds.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ROUND_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    summary = _summarise(spec, rows, cells, complete, ref["expert_return"], ref["random_return"])
    with (root / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
        w.writeheader()
        w.writerows([{k: ("" if v is None else v) for k, v in s.items()} for s in summary])
    return GridData(spec, ref, rows, summary, cells, complete)


def _read_rounds(
    spec: GridSpec, root: Path, expert: float | None, rand: float | None
) -> tuple[list[dict[str, Any]], dict[Cell, Path], dict[Cell, bool]]:
    """Every round of every cell of ``spec`` (its ``metrics.csv`` row, the cell's settings
    and the normalised return), each cell's directory, and whether it finished."""
    rows: list[dict[str, Any]] = []
    cells: dict[Cell, Path] = {}
    complete: dict[Cell, bool] = {}
    for cell in spec.cells():
        directory = cell_dir(root, spec, cell)
        cells[cell] = directory
        complete[cell] = is_complete(directory, spec.rounds, cell.method)
        for m in read_csv(directory / "metrics.csv"):
            mean = to_float(m.get("true_return_mean"))
            row: dict[str, Any] = dict(m)
            row.update(
                env_id=cell.env_id, method=cell.method, regime=cell.regime, teacher=cell.teacher,
                label_budget=cell.labels, seed=cell.seed, cell=str(directory.relative_to(root)),
            )  # fmt: skip
            row["normalized_return"] = normalized_return(mean, expert, rand) if mean is not None else ""
            rows.append(row)
    return rows, cells, complete


def _summarise(
    spec: GridSpec,
    rows: list[dict[str, Any]],
    cells: dict[Cell, Path],
    complete: dict[Cell, bool],
    expert: float | None,
    rand: float | None,
) -> list[dict[str, Any]]:
    """One summary row per method × regime × teacher × label budget with a finished seed,
    in the report's order (teacher, budget, regime, then the grid's method order)."""
    by_group: dict[tuple, dict[int, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        key = (row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]))
        by_group[key][int(row["seed"])].append(row)
    summary: list[dict[str, Any]] = []
    for key, seeds in by_group.items():
        finished = {
            s: rs for s, rs in seeds.items() if complete.get(Cell(key[0], key[1], key[2], key[3], key[4], s), False)
        }
        if finished:
            dirs = [cells[Cell(key[0], key[1], key[2], key[3], key[4], s)] for s in finished]
            summary.append(_group_summary(key, list(finished.values()), dirs, expert, rand))
    order = {m: i for i, m in enumerate(spec.methods)}
    summary.sort(key=lambda s: (s["teacher"], s["label_budget"], s["regime"], order.get(s["method"], 99)))
    return summary


def _group_summary(
    key: tuple, seed_rows: list[list[dict[str, Any]]], dirs: list[Path], expert: float | None, rand: float | None
) -> dict[str, Any]:
    """The summary row of group ``key`` from its finished seeds' rounds and directories."""
    per_seed = [_seed_stats(sorted(rs, key=lambda r: int(r["round"]))) for rs in seed_rows]
    cpu = [cpu_seconds(d) for d in dirs]
    ref_cpu = [cpu_seconds(d, at_reference_speed=True) for d in dirs]
    chosen = [picked_return(d, expert, rand) for d in dirs]
    by_ppo = [picked_return(d, expert, rand, by_ppo_reward=True) for d in dirs]
    # Labels to 0.8 means nothing for a method without labels (it would read "0").
    reached = [p["labels_to_0.8"] for p in per_seed if p["labels_to_0.8"] is not None] if uses_labels(key[1]) else []
    return {
        "env_id": key[0], "method": key[1], "regime": key[2], "teacher": key[3], "label_budget": key[4],
        "seeds": len(per_seed), "rounds_done": max(p["rounds"] for p in per_seed),
        "start_norm_mean": mean_of(p["start"] for p in per_seed),
        "final_norm_mean": mean_of(p["final"] for p in per_seed),
        "final_norm_std": std_of(p["final"] for p in per_seed),
        "best_norm_mean": mean_of(p["best"] for p in per_seed),
        "late_norm_mean": mean_of(p["late"] for p in per_seed),
        "final_return_mean": mean_of(p["final_return"] for p in per_seed),
        "worst_vs_start_mean": mean_of(p["worst_vs_start"] for p in per_seed),
        "rounds_below_start_mean": mean_of(p["rounds_below_start"] for p in per_seed),
        "labels_to_0.8": float(np.median(reached)) if reached else None,
        "reached_0.8": f"{len(reached)}/{len(per_seed)}",
        "final_corr_mean": mean_of(p["final_corr"] for p in per_seed),
        "wall_time_s_mean": mean_of(p["wall"] for p in per_seed),
        "cpu_time_s_mean": mean_of(cpu),
        "ref_cpu_time_s_mean": mean_of(ref_cpu),
        "ref_cpu_seeds": sum(c is not None for c in ref_cpu),
        "selected_norm_mean": mean_of(c[0] for c in chosen if c),
        "selected_rounds": " ".join(str(c[1]) for c in chosen if c),
        "ppo_picked_norm_mean": mean_of(c[0] for c in by_ppo if c),
        "ppo_picked_seeds": sum(c is not None for c in by_ppo),
        "ppo_picked_rounds": " ".join(str(c[1]) for c in by_ppo if c),
    }  # fmt: skip


def picked_return(
    directory: Path, expert: float | None, rand: float | None, by_ppo_reward: bool = False
) -> tuple[float, int] | None:
    """(normalised true return, round) of the policy the learned reward chose, if chosen
    (``by_ppo_reward``: the choice by the reward PPO trained on, where it was made)."""
    path = directory / SELECTION_FILE
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    if by_ppo_reward:
        data = data.get("ppo_reward_pick")
        if not data:
            return None
    norm = normalized_return(float(data["true_return_mean"]), expert, rand)
    return (norm, int(data["round"])) if not isinstance(norm, str) else None  # "": the expert's return unknown


def _seed_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    norms = [to_float(r["normalized_return"]) for r in rows]
    returns = [to_float(r["true_return_mean"]) for r in rows]
    start_return = returns[0]
    later = [r for r in returns[1:] if r is not None]
    # The last half of the rounds (6-10 of 10): one round's collapse or luck moves it less.
    last = int(rows[-1]["round"])
    late = [n for r, n in zip(rows, norms) if n is not None and int(r["round"]) > last / 2]
    labels_to = None
    for r, n in zip(rows, norms):
        if n is not None and n >= 0.8 and int(r["round"]) > 0:
            labels_to = int(r["labels"] or 0)
            break
    return {
        "rounds": int(rows[-1]["round"]),
        "start": norms[0],
        "final": norms[-1],
        "late": (sum(late) / len(late)) if late else None,
        "best": max((n for n in norms if n is not None), default=None),
        "final_return": returns[-1],
        "worst_vs_start": (min(later) / start_return) if later and start_return and start_return > 0 else None,
        "rounds_below_start": sum(1 for r in later if start_return is not None and r < start_return) if later else None,
        "labels_to_0.8": labels_to,
        "final_corr": to_float(rows[-1].get("return_corr")),
        "wall": to_float(rows[-1].get("wall_time_s")),
    }


def row_complete(data: GridData, row: dict[str, Any]) -> bool:
    """Whether the cell a ``rounds.csv`` row belongs to finished."""
    cell = Cell(row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]), int(row["seed"]))
    return data.complete.get(cell, False)
