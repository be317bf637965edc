"""Running the grid: every unfinished cell as a Ray task (``trainer.bench.on_ray``) that
runs the cell's process (``python -m trainer.bench run-cell DIR``, or the ``imitation``
peer in its own virtual environment) in the cell's own directory under ``ROOT/runs``
(``trainer.bench.cell_task``). A local Ray of ``jobs`` CPUs, or an existing cluster
(``address``). A finished cell is known by its files, so stopping the grid any way
(Ctrl-C, SIGTERM, kill -9 of this process) loses at most the rounds in progress:
starting it again skips finished cells and resumes the others where they stopped.
"""

from __future__ import annotations

import fcntl
import json
import shlex
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from trainer.bench.cell_task import PEER_DIR, PEER_PYTHON, PEER_SCRIPT, CellResult, finished
from trainer.bench.cells import cell_dir, describe_cell
from trainer.bench.grid import Cell, GridSpec, load_spec, merge_specs
from trainer.bench.timing import machine_description, timestamp
from trainer.files import atomic_write_bytes

Log = Callable[[str], None]


def peer_available() -> bool:
    """The imitation peer's venv is built (``benchmarks/imitation_peer/setup.sh`` finished)."""
    return (
        PEER_PYTHON.exists()
        and PEER_SCRIPT.exists()
        and (PEER_PYTHON.parent.parent / ".preflab-peer-installed").exists()
    )


def setup_peer(log: Log = print) -> None:
    """Build the imitation peer's own virtual environment (a minute or two, ~2 GB)."""
    log("building the imitation peer's venv (benchmarks/imitation_peer/setup.sh)")
    subprocess.run(["bash", str(PEER_DIR / "setup.sh")], check=True, stdout=subprocess.DEVNULL)


def run_grid(
    spec: GridSpec,
    root: Path,
    *,
    jobs: int = 1,
    address: str | None = None,
    log: Log = print,
    dry_run: bool = False,
) -> list[CellResult]:
    """Run every unfinished cell of ``spec`` under ``root``: on a local Ray of ``jobs``
    CPUs, or on the Ray cluster at ``address``.

    ``root/grid.json`` keeps the union of every grid run there (what the report covers);
    a cell another process is running (its lock is held) is left to that process.
    Raises :class:`~trainer.bench.on_ray.RayMissing` when there are cells to run and Ray
    is not installed, :class:`~trainer.bench.on_ray.NoCluster` when nothing answers at
    ``address``.
    """
    spec.check()
    results, todo = _plan(spec, root)
    if todo and not dry_run:
        from trainer.bench.on_ray import preflight

        preflight(address)  # Ray missing, no cluster there: say so before anything is written
    _save_grid(spec, root, dry_run=dry_run)
    done = sum(r.status == "done" for r in results)
    skipped = [r for r in results if r.status == "skipped"]
    log(f"grid: {len(spec.cells())} cells, {done} finished, {len(todo)} to run, {len(skipped)} skipped")
    if skipped:
        log(f"  skipped {len(skipped)} imitation cells: {skipped[0].message}")
    if dry_run:
        for cell in todo:
            log(f"  would run {describe_cell(cell)} in {cell_dir(root, spec, cell)}")
        return results + [CellResult(c, cell_dir(root, spec, c), "pending") for c in todo]
    if not todo:
        return results
    from trainer.bench.on_ray import run_on_ray

    return results + run_on_ray(spec, root, todo, jobs=jobs, address=address, log=log)


def _save_grid(spec: GridSpec, root: Path, *, dry_run: bool) -> None:
    """Merge ``spec`` into the grid saved in ``root`` and record the command (not on a dry
    run: that only checks the grids merge)."""
    root.mkdir(parents=True, exist_ok=True)
    # Two `bench paper` started together on one directory: each merges its grid into the
    # saved union under the lock, and the file is replaced whole, so neither reads half a
    # file nor drops what the other added.
    with (root / "grid.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        union = merge_specs(load_spec(root), spec) if (root / "grid.json").exists() else spec
        if not dry_run:
            _write_text(root / "grid.json", json.dumps(asdict(union), indent=2))
            _record_command(root)


def _plan(spec: GridSpec, root: Path) -> tuple[list[CellResult], list[Cell]]:
    """The cells already finished or skipped (the peer is not set up), and those to run."""
    todo: list[Cell] = []
    results: list[CellResult] = []
    for cell in spec.cells():
        directory = cell_dir(root, spec, cell)
        if finished(spec, cell, directory):
            results.append(CellResult(cell, directory, "done"))
        elif cell.method == "imitation" and not peer_available():
            results.append(
                CellResult(
                    cell,
                    directory,
                    "skipped",
                    message="imitation peer not set up: bash benchmarks/imitation_peer/setup.sh",
                )
            )
        else:
            todo.append(cell)
    return results, todo


def _record_command(root: Path) -> None:
    path = root / "commands.json"
    history = json.loads(path.read_text()) if path.exists() else []
    # Quoted as a shell would need it, so that the command pastes back as it ran (--sweep '').
    argv = shlex.join(["preflab", *sys.argv[1:]] if Path(sys.argv[0]).name == "preflab" else sys.argv)
    history.append({"at": timestamp(), "command": argv, "machine": machine_description()})
    _write_text(path, json.dumps(history, indent=2))


def _write_text(path: Path, text: str) -> None:
    """Replace ``path`` whole (temp file, fsync, rename): a reader never sees half of it."""
    atomic_write_bytes(path, text.encode())
