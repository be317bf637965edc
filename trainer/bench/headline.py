"""``benchmarks/headline.json``: the grids' results in one machine-readable summary, one
value per seed, written with the reports (``preflab bench report``).

A row is one (grid, env, path, demos, teacher, labels, steps, method) over its finished
seeds (``grid``: the results directory's name, e.g. ``product``):
``final`` is the last round's normalised true return, ``shipped`` that of the policy the
run ships (the learned reward's pick by the reward PPO trained on, else its raw pick,
else the last round), ``worst_over_bc`` the worst round after PPO starts over the
starting policy's return, ``cpu_min`` the CPU minutes the cell used (this machine's);
product-path rows add ``pace_s``, the teacher's seconds per answer.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from trainer.bench.aggregate import GridData, aggregate, picked_return
from trainer.bench.grid import load_spec
from trainer.bench.stats import to_float
from trainer.bench.timing import cpu_seconds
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
        finals, shipped, worst, cpu, cpu_ref = [], [], [], [], []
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
        out.append(
            {
                "grid": root.name, "env": spec.env_id, "path": spec.path if teacher != "none" else "in-process", "demos": regime,
                "teacher": teacher, "labels": labels, "steps": spec.steps, "method": method,
                "seeds": [c.seed for c in cells], "final": finals, "shipped": shipped,
                "worst_over_bc": worst, "cpu_min": cpu, "cpu_min_at_reference": cpu_ref,
                **({"pace_s": spec.teacher_pace} if spec.path == "product" and teacher != "none" else {}),
            }
        )  # fmt: skip
    return out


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
