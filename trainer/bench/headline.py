"""``benchmarks/headline.json``: the grids' results in one machine-readable summary, one
value per seed, written with the reports (``preflab bench report``).

A row is one (grid, env, path, demos, teacher, labels, steps, method) over its finished
seeds (``grid``: the results directory's name, e.g. ``product``):
``final`` is the last round's normalised true return, ``shipped`` that of the policy the
run ships (the learned reward's pick by the reward PPO trained on, else its raw pick,
else the last round), ``worst_over_bc`` the worst round after PPO starts over the
starting policy's return, ``cpu_min`` the CPU minutes the cell used (this machine's);
product-path rows add ``pace_s``, the teacher's seconds per answer, ``wall_min``, and
``label_to_model_mean_s`` / ``label_to_model_p90_s``: over the cell's labels, the seconds
from a label landing to the first reward fit that used it (the worker's
``label_latency.csv``).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.layout import LABEL_LATENCY_FILE
from trainer.bench.aggregate import GridData, aggregate, picked_return
from trainer.bench.grid import load_spec
from trainer.bench.stats import to_float
from trainer.bench.timing import cpu_seconds, wall_seconds
from trainer.files import atomic_write_bytes


def headline_rows(data: GridData, root: Path) -> list[dict[str, Any]]:
    """One row per method × regime × teacher × label budget with every finished seed."""
    spec, expert, rand = data.spec, data.ref["expert_return"], data.ref["random_return"]
    groups: dict[tuple[Any, ...], list[Any]] = {}
    for cell, done in data.complete.items():
        if done:
            groups.setdefault((cell.method, cell.regime, cell.teacher, cell.labels), []).append(cell)
    out = []
    for (method, regime, teacher, labels), cells in sorted(groups.items()):
        cells.sort(key=lambda c: c.seed)
        finals, shipped, worst, cpu, cpu_ref, wall, lat_mean, lat_p90 = [], [], [], [], [], [], [], []
        for cell in cells:
            rounds = sorted(
                (r for r in data.rows if r["cell"] == str(data.cells[cell].relative_to(root))),
                key=lambda r: int(r["round"]),
            )
            norms = [to_float(r["normalized_return"]) for r in rounds]
            returns = [to_float(r["true_return_mean"]) for r in rounds]
            finals.append(norms[-1])
            pick = picked_return(data.cells[cell], expert, rand, by_ppo_reward=True) or picked_return(
                data.cells[cell], expert, rand
            )
            shipped.append(pick[0] if pick else norms[-1])
            later = [r for r in returns[1:] if r is not None]
            start = returns[0]
            worst.append(min(later) / start if later and start and start > 0 else None)
            seconds = cpu_seconds(data.cells[cell])
            cpu.append(round(seconds / 60, 1) if seconds is not None else None)
            at_ref = cpu_seconds(data.cells[cell], at_reference_speed=True)
            cpu_ref.append(round(at_ref / 60, 1) if at_ref is not None else None)
            wall_s = wall_seconds(data.cells[cell])
            wall.append(round(wall_s / 60, 1) if wall_s is not None else None)
            waits = label_waits(data.cells[cell])
            lat_mean.append(round(float(np.mean(waits)), 2) if waits else None)
            lat_p90.append(round(float(np.percentile(waits, 90)), 2) if waits else None)
        out.append(
            {
                "grid": root.name, "env": spec.env_id, "path": spec.path if teacher != "none" else "in-process", "demos": regime,
                "teacher": teacher, "labels": labels, "steps": spec.steps, "method": method,
                "seeds": [c.seed for c in cells], "final": finals, "shipped": shipped,
                "worst_over_bc": worst, "cpu_min": cpu, "cpu_min_at_reference": cpu_ref,
                **({"pace_s": spec.teacher_pace, "wall_min": wall, "label_to_model_mean_s": lat_mean,
                    "label_to_model_p90_s": lat_p90} if spec.path == "product" and teacher != "none" else {}),
            }
        )  # fmt: skip
    return out


def label_waits(directory: Path) -> list[float]:
    """Each label's seconds from landing to the first reward fit that used it, from a
    product cell's ``label_latency.csv`` (a label of a resumed round: its last row)."""
    try:
        with (directory / LABEL_LATENCY_FILE).open(newline="") as f:
            last = {row["label_id"]: float(row["wait_s"]) for row in csv.DictReader(f)}
    except (OSError, KeyError, ValueError):
        return []
    return list(last.values())


def write_headline(roots: Iterable[Path], path: Path) -> Path:
    """Aggregate each results directory and write every row to ``path``."""
    rows: list[dict[str, Any]] = []
    for root in roots:
        spec = load_spec(root, known_methods_only=True)
        rows += headline_rows(aggregate(spec, root), root)
    return write_headline_rows(rows, path)


def write_headline_rows(rows: list[dict[str, Any]], path: Path) -> Path:
    """Write ``rows`` (:func:`headline_rows` of each grid) to ``path``."""
    doc = {"generated": datetime.now(UTC).isoformat(timespec="seconds"), "rows": rows}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
    return path
