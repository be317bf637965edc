"""Running the grid: every unfinished cell as a subprocess (``python -m trainer.bench
run-cell DIR``, or the ``imitation`` peer in its own virtual environment), ``jobs`` at a
time, each in its own directory under ``ROOT/runs``, so that cells run side by side and a
crash or Ctrl-C loses at most the round in progress: starting the grid again skips
finished cells and resumes the others where they stopped. SIGTERM stops the grid as
Ctrl-C does, and a cell's process ends with the grid's (``trainer.bench.__main__``).
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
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
from trainer.bench.grid import Cell, GridSpec, load_spec, merge_specs
from trainer.bench.timing import (
    SPEED_FILE,
    TIMING_FILE,
    add_timing,
    cell_speed,
    machine_description,
    speed_probe,
    timestamp,
    wait_with_cpu,
)
from trainer.files import atomic_write_bytes
from trainer.loop.rundir import STATE_FILE

REPO_ROOT = Path(__file__).resolve().parents[2]
PEER_DIR = REPO_ROOT / "benchmarks" / "imitation_peer"
PEER_PYTHON = PEER_DIR / ".venv" / "bin" / "python"
PEER_SCRIPT = PEER_DIR / "run_peer.py"
PARENT_ENV = "PREFLAB_BENCH_PARENT"
"""The environment variable that gives a cell's process the grid's pid."""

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


@dataclass
class CellResult:
    cell: Cell
    directory: Path
    status: str  # "done" (already), "ran", "failed", "skipped"
    seconds: float = 0.0
    message: str = ""


def run_grid(
    spec: GridSpec,
    root: Path,
    *,
    jobs: int = 1,
    log: Log = print,
    dry_run: bool = False,
) -> list[CellResult]:
    """Run every unfinished cell of ``spec`` under ``root`` (``jobs`` at a time).

    ``root/grid.json`` keeps the union of every grid run there (what the report covers);
    a cell another process is running (its lock is held) is left to that process.
    """
    spec.check()
    _save_grid(spec, root, dry_run=dry_run)
    results, todo = _plan(spec, root)
    done = sum(r.status == "done" for r in results)
    skipped = [r for r in results if r.status == "skipped"]
    log(f"grid: {len(spec.cells())} cells, {done} finished, {len(todo)} to run, {len(skipped)} skipped")
    if skipped:
        log(f"  skipped {len(skipped)} imitation cells: {skipped[0].message}")
    if dry_run:
        for cell, directory in todo:
            log(f"  would run {describe_cell(cell)} in {directory}")
        return results + [CellResult(c, d, "pending") for c, d in todo]
    return results + _run_all(_CellRunner(spec, log), todo, jobs)


def _save_grid(spec: GridSpec, root: Path, *, dry_run: bool) -> None:
    """Merge ``spec`` into the grid saved in ``root`` and record the command (not on a dry run)."""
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


def _plan(spec: GridSpec, root: Path) -> tuple[list[CellResult], list[tuple[Cell, Path]]]:
    """The cells already finished or skipped (the peer is not set up), and those to run."""
    todo: list[tuple[Cell, Path]] = []
    results: list[CellResult] = []
    for cell in spec.cells():
        directory = cell_dir(root, spec, cell)
        if is_complete(directory, spec.rounds, cell.method) and not needs_selection(
            directory, cell.method, spec.rounds
        ):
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
            todo.append((cell, directory))
    return results, todo


def _run_all(runner: _CellRunner, todo: list[tuple[Cell, Path]], jobs: int) -> list[CellResult]:
    """Run ``todo`` on ``jobs`` threads; Ctrl-C or SIGTERM ends the cells running."""
    results: list[CellResult] = []
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    futures = [pool.submit(runner.execute, item) for item in todo]
    # SIGTERM (`kill`, a service manager stopping it) stops the grid as Ctrl-C does: the
    # cells' processes are ended too, and the same command resumes them.
    restore = _sigterm_interrupts()
    try:
        for fut in futures:
            results.append(fut.result())
    except KeyboardInterrupt:
        runner.stop()
        runner.log("interrupted: run the same command again to resume")
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        restore()
    pool.shutdown(wait=True)
    return results


class _CellRunner:
    """Runs one cell at a time per thread, each in its own process; ``stop`` ends them."""

    def __init__(self, spec: GridSpec, log: Log) -> None:
        self.spec = spec
        self.log = log
        self.procs: dict[int, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()
        self.stopping = threading.Event()

    def stop(self) -> None:
        self.stopping.set()
        with self.lock:
            for proc in self.procs.values():
                proc.terminate()

    def execute(self, item: tuple[Cell, Path]) -> CellResult:
        cell, directory = item
        if self.stopping.is_set():
            return CellResult(cell, directory, "pending")
        settings = cell_settings(self.spec, cell)
        directory.mkdir(parents=True, exist_ok=True)
        lock_file = (directory / "cell.lock").open("a")
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock_file.close()
            self.log(f"busy  {describe_cell(cell)}: another `preflab bench` is running it")
            return CellResult(cell, directory, "busy")
        try:
            return self._execute_locked(cell, directory, settings)
        finally:
            lock_file.close()

    def _finished(self, cell: Cell, directory: Path) -> bool:
        return is_complete(directory, self.spec.rounds, cell.method) and not needs_selection(
            directory, cell.method, self.spec.rounds
        )

    def _execute_locked(self, cell: Cell, directory: Path, settings: dict[str, Any]) -> CellResult:
        complete = is_complete(directory, self.spec.rounds, cell.method)
        if complete and not needs_selection(directory, cell.method, self.spec.rounds):
            return CellResult(cell, directory, "done")
        (directory / "cell.json").write_text(json.dumps({"cell": asdict(cell), **settings}, indent=2))
        if not complete and (settings["kind"] == "imitation" or not resumable(directory)):
            # The peer restarts an interrupted run from scratch, and so does a run whose
            # checkpoints are gone (results are kept in git without their binaries).
            if (directory / STATE_FILE).exists():
                self.log(f"restart {describe_cell(cell)}: its partial run cannot be resumed here")
            clear_run_files(directory)
        code, seconds = self._run_timed(cell, directory, settings)
        if code == 0 and self._finished(cell, directory):
            self.log(f"done  {describe_cell(cell)} in {seconds:.0f}s")
            return CellResult(cell, directory, "ran", seconds)
        tail = _tail(directory / "run.log")
        self.log(f"FAILED {describe_cell(cell)} (exit {code}) — see {directory / 'run.log'}:\n{tail}")
        return CellResult(cell, directory, "failed", seconds, message=tail)

    def _run_timed(self, cell: Cell, directory: Path, settings: dict[str, Any]) -> tuple[int, float]:
        """Run the cell's process to its end, its output appended to ``run.log``, and add
        its wall and CPU seconds to ``timing.json``; its exit code and wall seconds."""
        # A cell that ran before without being timed: its total CPU time stays unknown.
        untimed = (directory / STATE_FILE).exists() and not (directory / TIMING_FILE).exists()
        cmd = _cell_command(settings, directory)
        # The peer's process samples nothing (trainer cells sample themselves): probe here.
        probe = speed_probe() if settings["kind"] == "imitation" else None
        (directory / SPEED_FILE).unlink(missing_ok=True)
        start = time.perf_counter()
        self.log(f"start {describe_cell(cell)}")
        with (directory / "run.log").open("ab") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=_cell_env())
            with self.lock:
                self.procs[proc.pid] = proc
            code, cpu = wait_with_cpu(proc)
            with self.lock:
                self.procs.pop(proc.pid, None)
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
    the path, and the grid's pid (the cell ends with it)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(REPO_ROOT))
    env[PARENT_ENV] = str(os.getpid())
    env.setdefault("MUJOCO_GL", "egl")
    return env


def _sigterm_interrupts() -> Callable[[], None]:
    """Have SIGTERM raise KeyboardInterrupt in the main thread (only there can a handler
    be set); returns what puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)

    return restore


def _tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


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
