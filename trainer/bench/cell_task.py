"""One cell, on whichever machine the scheduler (``trainer.bench.on_ray``) placed it: take
the cell's lock, run its process (``python -m trainer.bench run-cell DIR``, or the
``imitation`` peer in its own virtual environment) to its end, time it, and say how it
went. Everything the cell leaves is in its directory; nothing travels back but the
:class:`CellResult`.

The lock (``cell.lock``, an ``flock`` held for the cell's whole run by the process that
started it) is what keeps two drivers that run the same grid, on one machine or through
one cluster, from writing one cell's directory at once: the second finds it held and
leaves the cell alone ("busy"). The scheduler deduplicates nothing across drivers.
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trainer.bench.cells import (
    cell_dir,
    cell_settings,
    clear_run_files,
    describe_cell,
    is_complete,
    needs_selection,
    resumable,
)
from trainer.bench.grid import Cell, GridSpec
from trainer.bench.timing import (
    SPEED_FILE,
    TIMING_FILE,
    add_timing,
    cell_speed,
    speed_probe,
    timestamp,
    wait_with_cpu,
)
from trainer.loop.rundir import STATE_FILE

REPO_ROOT = Path(__file__).resolve().parents[2]
PEER_DIR = REPO_ROOT / "benchmarks" / "imitation_peer"
PEER_PYTHON = PEER_DIR / ".venv" / "bin" / "python"
PEER_SCRIPT = PEER_DIR / "run_peer.py"
PARENT_ENV = "PREFLAB_BENCH_PARENT"
"""The environment variable that gives a cell's process the pid of the process that
started it (the cell ends with it: ``trainer.bench.__main__``)."""


@dataclass
class CellResult:
    cell: Cell
    directory: Path
    status: str  # "done" (already), "ran", "failed", "skipped", "busy", "pending"
    seconds: float = 0.0
    message: str = ""
    notes: list[str] = field(default_factory=list)
    """What the driver should print about the cell (a restart, a failure's log tail)."""


def finished(spec: GridSpec, cell: Cell, directory: Path) -> bool:
    """The cell's run is over and nothing is left to do in its directory."""
    return is_complete(directory, spec.rounds, cell.method) and not needs_selection(directory, cell.method, spec.rounds)


def run_cell(spec: GridSpec, root: Path, cell: Cell, *, where: str = "") -> CellResult:
    """Run ``cell`` in its directory under ``root`` unless another process holds its lock
    or it finished meanwhile. ``where`` (the machine, as the scheduler names it) goes into
    ``run.log``."""
    directory = cell_dir(root, spec, cell)
    grid_file = root / "grid.json"
    if not grid_file.exists():
        message = (
            f"{grid_file} is not visible here ({where or os.uname().nodename}): on a cluster, --out must be a "
            "directory every node mounts at the same path"
        )
        return CellResult(
            cell, directory, "failed", message=message, notes=[f"FAILED {describe_cell(cell)}: {message}"]
        )
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / "cell.lock").open("a") as lock_file:
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            note = f"busy  {describe_cell(cell)}: another `preflab bench` is running it"
            return CellResult(cell, directory, "busy", notes=[note])
        return _run_locked(spec, cell, directory, where)


def _run_locked(spec: GridSpec, cell: Cell, directory: Path, where: str) -> CellResult:
    if finished(spec, cell, directory):
        return CellResult(cell, directory, "done")
    notes: list[str] = []
    settings = cell_settings(spec, cell)
    complete = is_complete(directory, spec.rounds, cell.method)
    (directory / "cell.json").write_text(json.dumps({"cell": asdict(cell), **settings}, indent=2))
    if not complete and (settings["kind"] == "imitation" or not resumable(directory)):
        # The peer restarts an interrupted run from scratch, and so does a run whose
        # checkpoints are gone (results are kept in git without their binaries).
        if (directory / STATE_FILE).exists():
            notes.append(f"restart {describe_cell(cell)}: its partial run cannot be resumed here")
        clear_run_files(directory)
    code, seconds = _run_timed(directory, settings, where)
    if code == 0 and finished(spec, cell, directory):
        return CellResult(cell, directory, "ran", seconds, notes=notes)
    tail = _tail(directory / "run.log")
    notes.append(f"FAILED {describe_cell(cell)} (exit {code}) — see {directory / 'run.log'}:\n{tail}")
    return CellResult(cell, directory, "failed", seconds, message=tail, notes=notes)


def _run_timed(directory: Path, settings: dict[str, Any], where: str) -> tuple[int, float]:
    """Run the cell's process to its end, its output appended to ``run.log``, and add its
    wall and CPU seconds to ``timing.json``; its exit code and wall seconds."""
    # A cell that ran before without being timed: its total CPU time stays unknown.
    untimed = (directory / STATE_FILE).exists() and not (directory / TIMING_FILE).exists()
    cmd = _cell_command(settings, directory)
    # The peer's process samples nothing (trainer cells sample themselves): probe here.
    probe = speed_probe() if settings["kind"] == "imitation" else None
    (directory / SPEED_FILE).unlink(missing_ok=True)
    start = time.perf_counter()
    with (directory / "run.log").open("ab") as out:
        # One line per start: where it ran and whose code, so a resumed cell's log says so.
        out.write(f"--- {timestamp()} start on {where or os.uname().nodename}, code {REPO_ROOT}\n".encode())
        out.flush()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=_cell_env())
        try:
            code, cpu = wait_with_cpu(proc)
        except BaseException:  # a task cancelled gently: the cell's process ends with it
            proc.terminate()
            proc.wait()
            raise
    seconds = time.perf_counter() - start
    add_timing(directory, wall=seconds, cpu=cpu, probe=cell_speed(directory, probe), partial=untimed)
    return code, seconds


def _cell_command(settings: dict[str, Any], directory: Path) -> list[str]:
    if settings["kind"] == "imitation":
        teacher_args: list[str] = []
        for key, value in settings["teacher_params"].items():
            teacher_args += [f"--{key.replace('_', '-')}", str(value)]
        return [
            str(PEER_PYTHON), str(PEER_SCRIPT), "--out", str(directory), "--env", settings["env_id"],
            "--seed", str(settings["seed"]), "--labels", str(settings["labels"]), "--steps", str(settings["steps"]),
            "--rounds", str(settings["rounds"]), "--teacher", settings["teacher"],
            "--eval-episodes", str(settings["eval_episodes"]), *teacher_args,
        ]  # fmt: skip
    if settings["kind"] == "product":
        return [sys.executable, "-m", "trainer.bench", "run-product-cell", str(directory)]
    if settings["kind"] == "sb3_ppo":
        return [sys.executable, "-m", "trainer.bench", "run-baseline-cell", str(directory)]
    return [sys.executable, "-m", "trainer.bench", "run-cell", str(directory)]


def _cell_env() -> dict[str, str]:
    """A cell process's environment: one thread for the maths libraries, the repository on
    the path, and this process's pid (the cell ends with it)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(REPO_ROOT))
    env[PARENT_ENV] = str(os.getpid())
    env.setdefault("MUJOCO_GL", "egl")
    return env


def _tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
