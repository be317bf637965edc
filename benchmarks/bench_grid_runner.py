"""How many grid cells an hour, and what does the scheduler cost per cell?

Runs the same small grid (``--cells`` BC-only Hopper cells of a few seconds each, seeds
0..N-1, ``--jobs`` at a time) through ``preflab bench paper`` with the code of each
``--ref`` (a git commit, checked out in a temporary worktree, so that a runner since
replaced stays measurable) and with this working tree (``--ref .``), one after the
other on a fresh results directory each, and prints per runner:

- the wall seconds from the command's start to its last ``done`` line (the cells phase:
  Python's start, the scheduler's start, every cell; not the report written after);
- cells per hour over that wall time;
- the scheduler's overhead per cell: ``(jobs × wall − Σ cell wall) / cells``, where a
  cell's wall is what its own ``timing.json`` recorded for its process; slot-seconds not
  spent inside a cell's process (the scheduler's start, a task's dispatch, idle slots at
  the end) spread over the cells;
- the start: seconds until the scheduler runs a first cell (the old runner's first
  ``start`` line, the Ray one's ``running N cells on``: Python's imports, the plan, and
  for Ray its local cluster), and the overhead per cell after it.

    .venv/bin/python benchmarks/bench_grid_runner.py --ref 623ed9b --ref . --cells 6 --jobs 2

Keep it small: a cell is ~10 s of one core; the machine's other jobs move the numbers
(the load average before and after each run is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "--methods", "bc_only", "--regimes", "few", "--teachers", "oracle", "--labels", "8", "--sweep", "",
    "--steps", "2048", "--rounds", "2", "--eval-episodes", "2", "--set", "n_envs=2", "--set", "bc_updates=50",
]  # fmt: skip


def _code_at(ref: str, scratch: Path) -> Path:
    """A checkout of ``ref`` (``.``: this working tree as it is)."""
    if ref == ".":
        return ROOT
    where = scratch / f"code-{ref}"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), ref], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    return where


def _compile(code: Path) -> None:
    """Byte-compile the checkout first: a fresh worktree's cells would each compile it."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", *(str(code / p) for p in ("app", "trainer", "preflab"))],
                   check=True, stdout=subprocess.DEVNULL)  # fmt: skip


def _measure(code: Path, out: Path, cells: int, jobs: int) -> dict[str, Any]:
    seeds = ",".join(str(s) for s in range(cells))
    cmd = [sys.executable, "-m", "preflab", "bench", "paper", "--out", str(out), "--doc", str(out / "report.md"),
           *TINY, "--seeds", seeds, "--jobs", str(jobs)]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(code), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    last_done = scheduling = None
    lines = []
    with subprocess.Popen(cmd, cwd=code, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())
            if line.startswith("done "):
                last_done = time.perf_counter() - start
            # The old runner says "start" as each cell starts; the Ray one "running N cells on" once Ray is up.
            if scheduling is None and (line.startswith("start ") or line.startswith("running ")):
                scheduling = time.perf_counter() - start
    total = time.perf_counter() - start
    if proc.returncode != 0 or last_done is None or scheduling is None:
        raise SystemExit(f"{code}: the grid failed (exit {proc.returncode}):\n" + "\n".join(lines[-30:]))
    timings = [json.loads(p.read_text()) for p in out.glob("runs/**/timing.json")]
    cell_walls = [t["wall_s"] for t in timings]
    if len(cell_walls) != cells:
        raise SystemExit(f"{code}: {len(cell_walls)} cells timed, expected {cells}")
    return {
        "cells": cells,
        "jobs": jobs,
        "wall_s": round(last_done, 1),
        "command_s": round(total, 1),
        "cells_per_hour": round(cells * 3600 / last_done),
        "cell_wall_mean_s": round(sum(cell_walls) / cells, 2),
        "cell_cpu_mean_s": round(sum(t["cpu_s"] for t in timings) / cells, 2),
        "overhead_per_cell_s": round((jobs * last_done - sum(cell_walls)) / cells, 2),
        "start_s": round(scheduling, 1),
        "overhead_per_cell_after_start_s": round((jobs * (last_done - scheduling) - sum(cell_walls)) / cells, 2),
        "load_before": round(load_before, 2),
        "load_after": round(os.getloadavg()[0], 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ref", action="append", default=[], help="a git commit, or . for this tree (repeatable)")
    parser.add_argument("--cells", type=int, default=6)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = parser.parse_args()
    refs = args.ref or ["."]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-grid-") as tmp:
        scratch = Path(tmp)
        try:
            for ref in refs:
                code = _code_at(ref, scratch)
                _compile(code)
                results[ref] = _measure(code, scratch / f"grid-{len(results)}", args.cells, args.jobs)
                print(ref, json.dumps(results[ref]), flush=True)
        finally:
            for ref in refs:
                if ref != "." and (scratch / f"code-{ref}").exists():
                    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(scratch / f"code-{ref}")],
                                   check=False)  # fmt: skip
            shutil.rmtree(scratch, ignore_errors=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
