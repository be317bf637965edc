"""``preflab bench paper``: the paper's comparison as a resumable grid of runs.

A *cell* is one run: (env, method, demo regime, teacher, label budget, seed). Every cell
is a ``trainer.run`` run (or the ``imitation`` peer, in its own virtual environment) in
its own directory under ``ROOT/runs``, started as a subprocess so that cells can run side
by side and a crash or Ctrl-C loses at most the round in progress: starting the grid
again skips finished cells and resumes the others where they stopped.

A cell's directory name ends with a hash of its full settings, so changing a setting
makes new cells instead of mixing results; the report reads only the cells of the grid it
is given. After the runs, :func:`aggregate` writes ``rounds.csv`` (every round of every
cell, with the normalised return), ``summary.csv`` (one row per method × regime ×
teacher × label budget, over seeds) and the plots, and :func:`write_report` turns those
files into ``docs/results.md``. Nothing in the report is typed in by hand.

Returns are normalised as (R − R_random) / (R_expert − R_random), with the bundled
expert's demo return as 1.0 and uniformly random actions (same evaluation episodes) as 0.

Each cell's ``timing.json`` keeps its wall and CPU seconds over all its starts, and the
machine's speed at each start (``speed_probe``), so that "one run under 25 min of one
core" is judged at the reference machine's speed (``REFERENCE_PROBE_S``), not at
whatever speed the session's machine had.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import itertools
import json
import math
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.contract.budget import first_round_share_for
from app.contract.settings import LearningSettings, describe, preset_values
from trainer.files import atomic_write_bytes
from trainer.run import (
    EVAL_SEED,
    METRIC_FIELDS,
    PPO_STATS_FILE,
    SELECTION_FILE,
    STATE_FILE,
    config_identity,
    normalized_return,
    selection_missing,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
PEER_DIR = REPO_ROOT / "benchmarks" / "imitation_peer"
PEER_PYTHON = PEER_DIR / ".venv" / "bin" / "python"
PEER_SCRIPT = PEER_DIR / "run_peer.py"

Log = Callable[[str], None]

METHODS_FILE = Path(__file__).with_name("grid_methods.toml")


def _load_methods() -> tuple[
    dict[str, tuple[str, dict[str, Any]]], dict[str, str], dict[str, str], frozenset[str], frozenset[str]
]:
    """The grid's methods, as data (grid_methods.toml): (base method, settings) by name,
    their labels and colours, the archived ones and those on the env's product preset."""
    data = tomllib.loads(METHODS_FILE.read_text())["methods"]
    methods = {name: (m["base"], dict(m.get("set", {}))) for name, m in data.items()}
    preset = frozenset(name for name, m in data.items() if m.get("preset"))
    labels = {name: m.get("label", name) for name, m in data.items()}
    colors = {name: m["color"] for name, m in data.items() if "color" in m}
    archived = frozenset(name for name, m in data.items() if m.get("archived"))
    return methods, labels, colors, archived, preset


# method name → (trainer.run method, settings it changes). "imitation" is the peer;
# "default" and its variants take the env's product preset first (GridSpec.run_config).
METHODS, METHOD_LABELS, METHOD_COLORS, ARCHIVED, ON_PRESET = _load_methods()
BC_COLOR = "#B22222"
# Demo regimes: the LearningSettings settings of the demos BC trains on.
REGIMES: dict[str, dict[str, int]] = {
    "few": {"demo_episodes": 0, "n_demo_segments": 5, "demo_segment_len": 60},  # 5 windows of 60 steps
    "some": {"demo_episodes": 4, "n_demo_segments": 0},  # 4 whole expert episodes
    "bundled": {"demo_episodes": 0, "n_demo_segments": 0},  # every bundled demo (what `preflab up` uses)
}
PATHS = ("in-process", "product")
TEACHERS: dict[str, tuple[str, dict[str, float]]] = {
    "oracle": ("oracle", {}),
    "mistake": ("mistake", {"eps_mistake": 0.1}),
}
BASELINES = ("sb3_ppo", "sb3_ppo_bc")  # plain SB3 PPO on the true reward (trainer.baseline_ppo)


def uses_demos(method: str) -> bool:
    return METHODS[method][0] not in ("pref_only", "imitation", "sb3_ppo")


def uses_labels(method: str) -> bool:
    """Methods with a teacher and a label budget (the others are one cell per demo regime)."""
    return METHODS[method][0] not in ("bc_only", "true_reward", *BASELINES)


@dataclass(frozen=True)
class Cell:
    env_id: str
    method: str
    regime: str  # "few" | "some" | "none" (no demos)
    teacher: str  # "oracle" | "mistake" | "none" (no labels)
    labels: int  # 0 for methods without labels
    seed: int


@dataclass
class GridSpec:
    """What the grid runs; saved with the results."""

    env_id: str = "Hopper-v5"
    methods: tuple[str, ...] = ("default", "bc_only", "bc_pref", "pref_only", "imitation", "true_reward")
    regimes: tuple[str, ...] = ("few", "some")
    teachers: tuple[str, ...] = ("oracle", "mistake")
    seeds: tuple[int, ...] = (0, 1, 2)
    labels: int = 500
    sweep: tuple[int, ...] = (100, 250, 1000)
    sweep_methods: tuple[str, ...] = ("default", "pref_only", "bc_pref", "imitation")
    steps: int = 1_000_000
    rounds: int = 10
    eval_episodes: int = 10
    overrides: dict[str, Any] = field(default_factory=dict)
    """Settings applied to every run cell (e.g. smaller nets for a quick grid)."""
    path: str = "in-process"
    """Where preference cells run: ``in-process`` (``trainer.run`` with the synthetic
    teacher) or ``product`` (server + worker + the teacher over REST,
    ``trainer.product_cell``). Cells without labels always run in-process."""
    teacher_pace: float = 0.0
    """Product path: seconds the teacher waits before each answer (3: a person's pace)."""

    def check(self) -> None:
        unknown = [m for m in (*self.methods, *self.sweep_methods) if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
        archived = sorted({m for m in (*self.methods, *self.sweep_methods) if m in ARCHIVED})
        if archived:
            raise ValueError(
                f"archived method(s) {', '.join(archived)}: they lost their comparison (trainer/grid_methods.toml says "
                "why); their cells stay in the reports, new ones are not run"
            )
        unknown = [r for r in self.regimes if r not in REGIMES]
        if unknown:
            raise ValueError(f"unknown demo regime(s) {', '.join(unknown)}; choose from {', '.join(REGIMES)}")
        unknown = [t for t in self.teachers if t not in TEACHERS]
        if unknown:
            raise ValueError(f"unknown teacher(s) {', '.join(unknown)}; choose from {', '.join(TEACHERS)}")
        if not self.seeds:
            raise ValueError("the grid needs at least one seed")
        if self.path not in PATHS:
            raise ValueError(f"unknown path {self.path!r}; choose one of {', '.join(PATHS)}")
        if self.teacher_pace < 0 or (self.teacher_pace > 0 and self.path != "product"):
            raise ValueError("--pace is seconds per answer (0 or more), on the product path only")
        names = set(LearningSettings.model_fields)
        bad = [k for k in self.overrides if k not in names or k in _CELL_FIELDS]
        if bad:
            raise ValueError(f"cannot set {', '.join(bad)}: not a run setting, or one the grid sets per cell")
        try:
            LearningSettings(env_id=self.env_id, **self.overrides)
        except ValidationError as exc:
            raise ValueError(describe(exc)) from None
        for budget in (self.labels, *self.sweep):
            if budget < self.rounds:
                raise ValueError(f"a budget of {budget} labels is fewer than one per round (--rounds {self.rounds})")

    def cells(self) -> list[Cell]:
        """Every cell, in the order they run: the headline comparison (first teacher, first
        regime) seed by seed, so a partial grid already compares every method on it; then
        the other regimes and teachers; then the label sweep."""
        out: list[Cell] = []
        for teacher in self.teachers:
            for regime in self.regimes:
                for seed in self.seeds:
                    for method in self.methods:
                        t = teacher if uses_labels(method) else "none"
                        r = regime if uses_demos(method) else "none"
                        labels = self.labels if uses_labels(method) else 0
                        cell = Cell(self.env_id, method, r, t, labels, seed)
                        if cell not in out:
                            out.append(cell)
        for seed in self.seeds:
            for budget in self.sweep:
                if budget == self.labels:
                    continue
                for method in self.methods:
                    if method not in self.sweep_methods or not uses_labels(method):
                        continue
                    regime = self.regimes[0] if uses_demos(method) else "none"
                    out.append(Cell(self.env_id, method, regime, self.teachers[0], budget, seed))
        return out

    def run_config(self, cell: Cell) -> LearningSettings:
        base_method, method_overrides = METHODS[cell.method]
        teacher, teacher_params = TEACHERS.get(cell.teacher, ("oracle", {}))
        config = dict(
            env_id=cell.env_id,
            method=base_method if base_method != "imitation" else "pref_only",
            teacher=teacher,
            teacher_params=dict(teacher_params),
            labels=cell.labels or self.labels,
            steps=self.steps,
            rounds=self.rounds,
            seed=cell.seed,
            eval_episodes=self.eval_episodes,
            **REGIMES.get(cell.regime, {}),
        )
        on_preset = cell.method in ON_PRESET
        if on_preset:  # the product's preset for this env, as the worker resolves it, then the variant's changes
            preset = {k: v for k, v in preset_values(cell.env_id).items() if k not in _DEMO_FIELDS}
            method_overrides = {**preset, **method_overrides}
        overrides = {**self.overrides, **method_overrides}
        # A method may ask for a least number of labels in round 1; the share that gives
        # it depends on the cell's budget (app.contract.budget.first_round_share_for).
        least = overrides.pop("first_round_min_labels", None) if not on_preset else None
        if least is not None:
            overrides["first_round_labels"] = first_round_share_for(int(least), config["labels"], config["rounds"])
        return LearningSettings(**{**config, **overrides})


_DEMO_FIELDS = {"demo_episodes", "n_demo_segments", "demo_segment_len"}  # the regime's, not the preset's
_CELL_FIELDS = {"env_id", "method", "teacher", "teacher_params", "labels", "steps", "rounds", "seed", "eval_episodes"}


_GRID_LISTS = ("methods", "regimes", "teachers", "seeds", "sweep", "sweep_methods")


def merge_specs(saved: GridSpec, new: GridSpec) -> GridSpec:
    """One results directory holds one budget; a later run may add methods, regimes,
    teachers, seeds or label budgets to it (the union is what the report covers)."""
    differ = [
        k for k in ("env_id", "labels", "steps", "rounds", "eval_episodes", "overrides", "path", "teacher_pace")
        if getattr(saved, k) != getattr(new, k)
    ]  # fmt: skip
    if differ:
        detail = ", ".join(f"{k} {getattr(saved, k)!r} there, {getattr(new, k)!r} asked" for k in differ)
        raise ValueError(f"the results directory holds a grid with other settings ({detail}); pass another --out")

    def union(a: tuple[Any, ...], b: tuple[Any, ...]) -> tuple[Any, ...]:
        return tuple(dict.fromkeys([*a, *b]))

    return replace(saved, **{k: union(getattr(saved, k), getattr(new, k)) for k in _GRID_LISTS})


def quick_spec(**kw: Any) -> GridSpec:
    """A grid that finishes in a few minutes on one core: one seed, the oracle, few demos,
    every method, 16k PPO steps in 2 rounds and 40 labels."""
    spec = GridSpec(
        regimes=("few",),
        teachers=("oracle",),
        seeds=(0,),
        labels=40,
        sweep=(),
        steps=16_384,
        rounds=2,
        eval_episodes=3,
        overrides={"value_warmup_timesteps": 2048, "reward_epochs": 20, "bc_updates": 300},
    )
    return replace(spec, **kw)


# --------------------------------------------------------------------------- cells on disk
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
    config = config_identity(spec.run_config(cell).dump())
    if spec.path == "product" and uses_labels(cell.method):
        return {"kind": "product", "config": config, "pace": spec.teacher_pace}
    return {"kind": "run", "config": config}


def baseline_config(spec: GridSpec, cell: Cell) -> Any:
    """A plain SB3 PPO cell's settings (``trainer.baseline_ppo``): from scratch, or from a
    clone of the cell's demo regime."""
    from trainer.baseline_ppo import BaselineConfig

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


PARENT_ENV = "PREFLAB_BENCH_PARENT"


def _exit_with_parent() -> None:
    """Make this cell's process end when the ``bench paper`` that started it does, however
    it ends (SIGKILL, a closed terminal): on Linux the kernel then sends it SIGTERM
    (``PR_SET_PDEATHSIG``). Without it an orphaned cell ran on, holding a core and writing
    its run directory, while the grid was started again beside it."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(parent):  # the parent died before the call above
        raise SystemExit("the `preflab bench paper` that started this cell has ended; not running it")


def _run_cell_main(directory: Path) -> int:
    """Entry point of one run cell's subprocess: the run described by ``cell.json``."""
    from trainer.run import run

    _exit_with_parent()
    _sample_speed(directory / SPEED_FILE)

    settings = json.loads((directory / "cell.json").read_text())
    config = LearningSettings(**settings["config"])
    run(config, directory, log=lambda line: print(line, flush=True))
    return 0


# --------------------------------------------------------------------------- running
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
    done = sum(r.status == "done" for r in results)
    skipped = [r for r in results if r.status == "skipped"]
    log(f"grid: {len(spec.cells())} cells, {done} finished, {len(todo)} to run, {len(skipped)} skipped")
    if skipped:
        log(f"  skipped {len(skipped)} imitation cells: {skipped[0].message}")
    if dry_run:
        for cell, directory in todo:
            log(f"  would run {_describe(cell)} in {directory}")
        return results + [CellResult(c, d, "pending") for c, d in todo]

    procs: dict[int, subprocess.Popen[bytes]] = {}
    lock = threading.Lock()
    stopping = threading.Event()

    def execute(item: tuple[Cell, Path]) -> CellResult:
        cell, directory = item
        if stopping.is_set():
            return CellResult(cell, directory, "pending")
        settings = cell_settings(spec, cell)
        directory.mkdir(parents=True, exist_ok=True)
        lock_file = (directory / "cell.lock").open("a")
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock_file.close()
            log(f"busy  {_describe(cell)}: another `preflab bench` is running it")
            return CellResult(cell, directory, "busy")
        try:
            return _execute_locked(cell, directory, settings)
        finally:
            lock_file.close()

    def _execute_locked(cell: Cell, directory: Path, settings: dict[str, Any]) -> CellResult:
        complete = is_complete(directory, spec.rounds, cell.method)
        if complete and not needs_selection(directory, cell.method, spec.rounds):
            return CellResult(cell, directory, "done")
        (directory / "cell.json").write_text(json.dumps({"cell": asdict(cell), **settings}, indent=2))
        if not complete and (settings["kind"] == "imitation" or not _resumable(directory)):
            # The peer restarts an interrupted run from scratch, and so does a run whose
            # checkpoints are gone (results are kept in git without their binaries).
            if (directory / STATE_FILE).exists():
                log(f"restart {_describe(cell)}: its partial run cannot be resumed here")
            _clear_run_files(directory)
        # A cell that ran before without being timed: its total CPU time stays unknown.
        untimed = (directory / STATE_FILE).exists() and not (directory / TIMING_FILE).exists()
        cmd = _cell_command(settings, directory)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(REPO_ROOT))
        env[PARENT_ENV] = str(os.getpid())
        env.setdefault("MUJOCO_GL", "egl")
        # The peer's process samples nothing (trainer cells sample themselves): probe here.
        probe = speed_probe() if settings["kind"] == "imitation" else None
        (directory / SPEED_FILE).unlink(missing_ok=True)
        start = time.perf_counter()
        log(f"start {_describe(cell)}")
        with (directory / "run.log").open("ab") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env)
            with lock:
                procs[proc.pid] = proc
            code, cpu = _wait_with_cpu(proc)
            with lock:
                procs.pop(proc.pid, None)
        seconds = time.perf_counter() - start
        _add_timing(directory, wall=seconds, cpu=cpu, probe=_cell_speed(directory, probe), partial=untimed)
        if (
            code == 0
            and is_complete(directory, spec.rounds, cell.method)
            and not needs_selection(directory, cell.method, spec.rounds)
        ):
            log(f"done  {_describe(cell)} in {seconds:.0f}s")
            return CellResult(cell, directory, "ran", seconds)
        tail = _tail(directory / "run.log")
        log(f"FAILED {_describe(cell)} (exit {code}) — see {directory / 'run.log'}:\n{tail}")
        return CellResult(cell, directory, "failed", seconds, message=tail)

    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    futures = [pool.submit(execute, item) for item in todo]
    # SIGTERM (`kill`, a service manager stopping it) stops the grid as Ctrl-C does: the
    # cells' processes are ended too, and the same command resumes them.
    restore = _sigterm_interrupts()
    try:
        for fut in futures:
            results.append(fut.result())
    except KeyboardInterrupt:
        stopping.set()
        with lock:
            for proc in procs.values():
                proc.terminate()
        log("interrupted: run the same command again to resume")
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        restore()
    pool.shutdown(wait=True)
    return results


def _sigterm_interrupts() -> Callable[[], None]:
    """Have SIGTERM raise KeyboardInterrupt in the main thread (only there can a handler
    be set); returns what puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _wait_with_cpu(proc: subprocess.Popen[bytes]) -> tuple[int, float]:
    """Wait for ``proc``; its exit code and the CPU seconds (user + system) it used."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_utime + usage.ru_stime


TIMING_FILE = "timing.json"

# What `speed_probe` takes on the reference machine, a python-svc machine on which a
# 1M-step Hopper cell takes about 16-18 CPU-min (a loop of 10M additions in 0.7-0.8 s):
# 0.147-0.157 s measured by the grid at the start of three cells, each with a cell
# running on the other core. CPU times "at reference speed" are scaled by it.
REFERENCE_PROBE_S = 0.150


def speed_probe() -> float:
    """CPU seconds this thread takes for a fixed pure-Python loop (best of 3, about 0.15 s
    on the reference machine). A cell's CPU time × REFERENCE_PROBE_S / this is its CPU time
    at the reference speed, which is what "25 min of one core here" is measured against:
    machines of one kind differed 3.9× per core from one session to the next."""
    best = math.inf
    for _ in range(3):
        start = time.thread_time()
        total = 0
        for i in range(3_000_000):
            total += i * i % 7
        best = min(best, time.thread_time() - start)
    return best


SPEED_FILE = "speed.json"
SPEED_EVERY_S = 120.0


def _sample_speed(path: Path, every: float = SPEED_EVERY_S) -> Callable[[], None]:
    """In a cell's process: ``speed_probe()`` now and every ``every`` seconds (a daemon
    thread; about 0.2 % of the cell's CPU), written to ``path``. The machine's speed as the
    cell meets it: one probe before the cell, beside whatever the other core was doing
    then, read 0.147-0.238 s on one machine within a minute. Returns what stops it."""
    stop = threading.Event()

    def loop() -> None:
        samples: list[float] = []
        while not stop.is_set():
            samples.append(round(speed_probe(), 4))
            atomic_write_bytes(path, json.dumps(samples).encode())
            stop.wait(every)

    thread = threading.Thread(target=loop, name="speed-probe", daemon=True)
    thread.start()

    def stop_sampling() -> None:
        stop.set()
        thread.join()

    return stop_sampling


def _cell_speed(directory: Path, fallback: float | None) -> float | None:
    """The median of the speed samples the cell's process left (removed once read), else
    ``fallback``."""
    path = directory / SPEED_FILE
    try:
        samples = [float(x) for x in json.loads(path.read_text())]
        path.unlink()
    except (OSError, ValueError, TypeError):
        return fallback
    return float(np.median(samples)) if samples else fallback


def _add_timing(directory: Path, *, wall: float, cpu: float, probe: float | None = None, partial: bool = False) -> None:
    """Wall and CPU seconds of a cell, summed over the starts it took (resumes included),
    and each start's CPU seconds with ``probe``, its machine's ``speed_probe()`` (None: not
    measured), so the report can scale each start to the reference speed.
    ``partial``: the cell had run before without being timed (its total is unknown)."""
    path = directory / TIMING_FILE
    data = json.loads(path.read_text()) if path.exists() else {"wall_s": 0.0, "cpu_s": 0.0, "starts": 0}
    data.setdefault("per_start", []).append({"cpu_s": cpu, "probe_s": None if probe is None else round(probe, 4)})
    data.update(wall_s=data["wall_s"] + wall, cpu_s=data["cpu_s"] + cpu, starts=data["starts"] + 1)
    if partial:
        data["partial"] = True
    path.write_text(json.dumps(data, indent=2))


def _reference_cpu(data: dict[str, Any]) -> float | None:
    """The CPU seconds of ``timing.json``'s ``data`` at the reference machine's speed; None
    unless every start's machine was measured."""
    starts = data.get("per_start")
    if starts is None and data.get("starts") == 1 and len(data.get("probe_s", [])) == 1:
        starts = [{"cpu_s": data["cpu_s"], "probe_s": data["probe_s"][0]}]  # written before per_start existed
    if not starts or len(starts) != data.get("starts") or any(not s.get("probe_s") for s in starts):
        return None
    return sum(float(s["cpu_s"]) * REFERENCE_PROBE_S / float(s["probe_s"]) for s in starts)


def _cpu_seconds(directory: Path, *, at_reference_speed: bool = False) -> float | None:
    """The cell's CPU seconds over all its starts (``at_reference_speed``: scaled to the
    reference machine's speed); None when unknown."""
    path = directory / TIMING_FILE
    try:
        data = json.loads(path.read_text())
        if data.get("partial"):
            return None
        return _reference_cpu(data) if at_reference_speed else float(data["cpu_s"])
    except (OSError, ValueError, KeyError):
        return None


def _resumable(directory: Path) -> bool:
    """A partial ``trainer.run`` directory whose last complete round's policy is on disk."""
    state_path = directory / STATE_FILE
    if not state_path.exists():
        return True  # nothing to resume: a fresh start
    try:
        done = int(json.loads(state_path.read_text())["completed_round"])
    except (OSError, ValueError, KeyError):
        return False
    return (directory / "checkpoints" / f"round_{done:03d}" / "policy.zip").exists()


def _clear_run_files(directory: Path) -> None:
    """Everything a run wrote, so that it starts again from nothing (cell.json and the
    log stay)."""
    for child in directory.iterdir():
        if child.name in ("cell.json", "run.log", "cell.lock", TIMING_FILE):
            continue
        if child.is_dir():
            shutil.rmtree(child)
        else:
            child.unlink()


def _describe(cell: Cell) -> str:
    parts = [cell.method, cell.regime if cell.regime != "none" else "", cell.teacher if cell.teacher != "none" else ""]
    labels = f"{cell.labels} labels" if cell.labels else ""
    return " ".join(p for p in [*parts, labels, f"seed {cell.seed}"] if p)


def _missing_lines(missing: Sequence[Cell], most: int = 80) -> list[str]:
    """One line per (method, regime, teacher, label budget) with its unfinished seeds, in
    the grid's order (the first ``most``)."""
    seeds: dict[Cell, list[int]] = {}
    for c in missing:
        seeds.setdefault(replace(c, seed=0), []).append(c.seed)
    out = []
    for key, missed in seeds.items():
        head = _describe(key).rsplit(" seed ", 1)[0]
        out.append(f"- {head}: seed{'s' if len(missed) > 1 else ''} {', '.join(map(str, sorted(missed)))}")
    if len(out) > most:
        out = out[:most] + [f"- … and {len(out) - most} more"]
    return out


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
    history.append({"at": _now(), "command": argv, "machine": machine_description()})
    _write_text(path, json.dumps(history, indent=2))


def _write_text(path: Path, text: str) -> None:
    """Replace ``path`` whole (temp file, fsync, rename): a reader never sees half of it."""
    atomic_write_bytes(path, text.encode())


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}: {os.cpu_count()} CPUs ({cpu}), Python {platform.python_version()}, {platform.system()}"


# --------------------------------------------------------------------------- aggregation
ROUND_FIELDS = ["env_id", "method", "regime", "teacher", "label_budget", "seed", "cell"] + METRIC_FIELDS
SUMMARY_FIELDS = [
    "env_id", "method", "regime", "teacher", "label_budget", "seeds", "rounds_done",
    "start_norm_mean", "final_norm_mean", "final_norm_std", "best_norm_mean", "final_return_mean",
    "worst_vs_start_mean", "rounds_below_start_mean", "labels_to_0.8", "reached_0.8",
    "final_corr_mean", "wall_time_s_mean", "cpu_time_s_mean", "selected_norm_mean", "selected_rounds",
    "ref_cpu_time_s_mean", "ref_cpu_seeds", "late_norm_mean", "ppo_picked_norm_mean", "ppo_picked_seeds",
    "ppo_picked_rounds",
]  # fmt: skip


def reference(root: Path, spec: GridSpec) -> dict[str, float | None]:
    """Expert and random returns for the grid's env (measured once, saved)."""
    path = root / "reference.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("env_id") == spec.env_id and saved.get("eval_episodes") == spec.eval_episodes:
            return saved
    from trainer.run import reference_returns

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


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _f(value: Any) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(out) else out


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _std(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.std(vals)) if vals else None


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
    expert, rand = ref["expert_return"], ref["random_return"]
    rows: list[dict[str, Any]] = []
    cells: dict[Cell, Path] = {}
    complete: dict[Cell, bool] = {}
    for cell in spec.cells():
        directory = cell_dir(root, spec, cell)
        cells[cell] = directory
        complete[cell] = is_complete(directory, spec.rounds, cell.method)
        for m in _read_csv(directory / "metrics.csv"):
            mean = _f(m.get("true_return_mean"))
            row: dict[str, Any] = dict(m)
            row.update(
                env_id=cell.env_id, method=cell.method, regime=cell.regime, teacher=cell.teacher,
                label_budget=cell.labels, seed=cell.seed, cell=str(directory.relative_to(root)),
            )  # fmt: skip
            row["normalized_return"] = normalized_return(mean, expert, rand) if mean is not None else ""
            rows.append(row)
    with (root / "rounds.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ROUND_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    by_group: dict[tuple, dict[int, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        key = (row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]))
        by_group[key][int(row["seed"])].append(row)
    summary: list[dict[str, Any]] = []
    for key, seeds in by_group.items():
        finished = {
            s: rs for s, rs in seeds.items() if complete.get(Cell(key[0], key[1], key[2], key[3], key[4], s), False)
        }
        if not finished:
            continue
        per_seed = [_seed_stats(sorted(rs, key=lambda r: int(r["round"]))) for rs in finished.values()]
        cpu = [_cpu_seconds(cells[Cell(key[0], key[1], key[2], key[3], key[4], s)]) for s in finished]
        ref_cpu = [
            _cpu_seconds(cells[Cell(key[0], key[1], key[2], key[3], key[4], s)], at_reference_speed=True)
            for s in finished
        ]
        chosen = [_selection(cells[Cell(key[0], key[1], key[2], key[3], key[4], s)], expert, rand) for s in finished]
        by_ppo = [
            _selection(cells[Cell(key[0], key[1], key[2], key[3], key[4], s)], expert, rand, by_ppo_reward=True)
            for s in finished
        ]
        # Labels to 0.8 means nothing for a method without labels (it would read "0").
        reached = (
            [p["labels_to_0.8"] for p in per_seed if p["labels_to_0.8"] is not None] if uses_labels(key[1]) else []
        )
        summary.append(
            {
                "env_id": key[0], "method": key[1], "regime": key[2], "teacher": key[3], "label_budget": key[4],
                "seeds": len(per_seed), "rounds_done": max(p["rounds"] for p in per_seed),
                "start_norm_mean": _mean(p["start"] for p in per_seed),
                "final_norm_mean": _mean(p["final"] for p in per_seed),
                "final_norm_std": _std(p["final"] for p in per_seed),
                "best_norm_mean": _mean(p["best"] for p in per_seed),
                "late_norm_mean": _mean(p["late"] for p in per_seed),
                "final_return_mean": _mean(p["final_return"] for p in per_seed),
                "worst_vs_start_mean": _mean(p["worst_vs_start"] for p in per_seed),
                "rounds_below_start_mean": _mean(p["rounds_below_start"] for p in per_seed),
                "labels_to_0.8": float(np.median(reached)) if reached else None,
                "reached_0.8": f"{len(reached)}/{len(per_seed)}",
                "final_corr_mean": _mean(p["final_corr"] for p in per_seed),
                "wall_time_s_mean": _mean(p["wall"] for p in per_seed),
                "cpu_time_s_mean": _mean(cpu),
                "ref_cpu_time_s_mean": _mean(ref_cpu),
                "ref_cpu_seeds": sum(c is not None for c in ref_cpu),
                "selected_norm_mean": _mean(c[0] for c in chosen if c),
                "selected_rounds": " ".join(str(c[1]) for c in chosen if c),
                "ppo_picked_norm_mean": _mean(c[0] for c in by_ppo if c),
                "ppo_picked_seeds": sum(c is not None for c in by_ppo),
                "ppo_picked_rounds": " ".join(str(c[1]) for c in by_ppo if c),
            }
        )  # fmt: skip
    order = {m: i for i, m in enumerate(spec.methods)}
    summary.sort(key=lambda s: (s["teacher"], s["label_budget"], s["regime"], order.get(s["method"], 99)))
    with (root / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
        w.writeheader()
        w.writerows([{k: ("" if v is None else v) for k, v in s.items()} for s in summary])
    return GridData(spec, ref, rows, summary, cells, complete)


def _selection(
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
    return (norm, int(data["round"])) if norm != "" else None


def _seed_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    norms = [_f(r["normalized_return"]) for r in rows]
    returns = [_f(r["true_return_mean"]) for r in rows]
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
        "final_corr": _f(rows[-1].get("return_corr")),
        "wall": _f(rows[-1].get("wall_time_s")),
    }


# --------------------------------------------------------------------------- plots
def _curve(rows: list[dict[str, Any]], x_key: str) -> tuple[list[tuple[float, float]], list[float]]:
    """Mean ± std over seeds of the normalised return per round."""
    by_round: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        n = _f(r["normalized_return"])
        x = _f(r[x_key])
        if n is not None and x is not None:
            by_round[int(r["round"])].append((x, n))
    points, spread = [], []
    for rnd in sorted(by_round):
        xs, ns = zip(*by_round[rnd])
        points.append((float(np.mean(xs)), float(np.mean(ns))))
        spread.append(float(np.std(ns)))
    return points, spread


def write_plots(data: GridData, out_dir: Path) -> dict[str, str]:
    """SVG figures (the paper's Figures 4, 3a, 3b and a label sweep); name → file name."""
    from app.contract.charts import RefLine, Series, line_chart

    spec = data.spec
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: dict[str, str] = {}
    done_rows = [r for r in data.rows if _row_complete(data, r)]

    def write(name: str, svg: str) -> None:
        (out_dir / f"{name}.svg").write_text(str(svg))
        figures[name] = f"{name}.svg"

    for teacher in spec.teachers:
        for regime in spec.regimes:
            series = []
            refs = [RefLine("expert", 1.0, "#000000", "4 3")]
            for method in spec.methods:
                rows = [
                    r for r in done_rows
                    if r["method"] == method and int(r["label_budget"]) in (0, spec.labels)
                    and r["regime"] in (regime, "none") and r["teacher"] in (teacher, "none")
                ]  # fmt: skip
                if not rows:
                    continue
                if method == "bc_only":
                    bc = _mean(_f(r["normalized_return"]) for r in rows)
                    if bc is not None:
                        refs.append(RefLine("BC only", bc, BC_COLOR, "2 3"))
                    continue
                points, spread = _curve(rows, "env_steps")
                series.append(Series(METHOD_LABELS.get(method, method), points, spread, METHOD_COLORS.get(method)))
            write(
                f"fig4_{regime}_{teacher}",
                line_chart(
                    series, title=f"{spec.env_id}: normalised true return, {regime} demos, {teacher} teacher, "
                    f"{spec.labels} labels", x_label="PPO env steps", y_label="normalised return",
                    chart_id=f"fig4-{regime}-{teacher}", ref_lines=refs, integer_x=False,
                ),
            )  # fmt: skip

    # Figure 3a: the BC loss curve per demo regime (mean over seeds).
    series = []
    for regime in spec.regimes:
        curves: dict[int, list[float]] = defaultdict(list)
        for cell, directory in data.cells.items():
            if (
                cell.regime != regime
                or METHODS[cell.method][0] not in ("bc_only", "bc_pref")
                or not data.complete[cell]
            ):
                continue
            for r in _read_csv(directory / "checkpoints" / "round_000" / "bc_loss.csv"):
                curves[int(r["updates"])].append(float(r["train_loss"]))
        if curves:
            series.append(Series(f"{regime} demos", [(u, float(np.mean(v))) for u, v in sorted(curves.items())]))
    write(
        "fig3a_bc_loss",
        line_chart(series, title="BC loss (MSE to the demo actions)", x_label="gradient steps", y_label="train loss",
                   chart_id="fig3a"),
    )  # fmt: skip

    # Figure 3b: the reward net's loss after each round's fit (headline budget, first teacher).
    series = []
    for method in spec.methods:
        if METHODS[method][0] not in ("bc_pref", "pref_only"):
            continue
        for kind in ("train_loss", "val_loss"):
            per_round: dict[int, list[float]] = defaultdict(list)
            for cell, directory in data.cells.items():
                if cell.method != method or cell.labels != spec.labels or cell.teacher != spec.teachers[0]:
                    continue
                if cell.regime not in (spec.regimes[0], "none") or not data.complete[cell]:
                    continue
                last: dict[int, float] = {}
                for r in _read_csv(directory / "reward_fit.csv"):
                    v = _f(r.get(kind))
                    if v is not None:
                        last[int(r["round"])] = v
                for rnd, v in last.items():
                    per_round[rnd].append(v)
            if per_round:
                label = f"{METHOD_LABELS.get(method, method)}, {'train' if kind == 'train_loss' else 'validation'}"
                series.append(Series(label, [(k, float(np.mean(v))) for k, v in sorted(per_round.items())]))
    write(
        "fig3b_reward_loss",
        line_chart(series, title="Reward model loss after each round's fit (Bradley-Terry cross-entropy)",
                   x_label="round", y_label="loss", chart_id="fig3b"),
    )  # fmt: skip

    # Final normalised return against the label budget.
    budgets = sorted({spec.labels, *spec.sweep})
    if len(budgets) > 1:
        series = []
        for method in spec.methods:
            if method not in spec.sweep_methods:
                continue
            pts, spread = [], []
            for s in data.summary:
                if (
                    (
                        s["method"] == method
                        and s["teacher"] == spec.teachers[0]
                        and s["regime"] in (spec.regimes[0], "none")
                    )
                    and s["label_budget"] in budgets
                    and s["final_norm_mean"] is not None
                ):
                    pts.append((s["label_budget"], s["final_norm_mean"]))
                    spread.append(s["final_norm_std"] or 0.0)
            if pts:
                order = np.argsort([p[0] for p in pts])
                series.append(
                    Series(
                        METHOD_LABELS.get(method, method),
                        [pts[i] for i in order],
                        [spread[i] for i in order],
                        METHOD_COLORS.get(method),
                    )
                )
        write(
            "labels_sweep",
            line_chart(series, title="Final normalised return against the number of labels", x_label="labels",
                       y_label="normalised return", chart_id="labels", ref_lines=[RefLine("expert", 1.0, "#000000", "4 3")]),
        )  # fmt: skip
    return figures


def _row_complete(data: GridData, row: dict[str, Any]) -> bool:
    cell = Cell(row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]), int(row["seed"]))
    return data.complete.get(cell, False)


# --------------------------------------------------------------------------- the report
def load_spec(root: Path, *, known_methods_only: bool = False) -> GridSpec:
    """The grid saved in ``root``. With ``known_methods_only`` (the report), methods this
    version of preflab does not define are left out: a ``bench paper`` started before
    another one added a method to the same directory still writes its report."""
    saved = json.loads((root / "grid.json").read_text())
    for key in ("methods", "regimes", "teachers", "seeds", "sweep", "sweep_methods"):
        saved[key] = tuple(saved[key])
    if known_methods_only:
        for key in ("methods", "sweep_methods"):
            saved[key] = tuple(m for m in saved[key] if m in METHODS)
    return GridSpec(**saved)


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or value == "":
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _find(summary: list[dict[str, Any]], method: str, regime: str, teacher: str, labels: int) -> dict[str, Any] | None:
    for s in summary:
        if (
            (s["method"], s["label_budget"]) == (method, labels)
            and s["regime"] in (regime, "none")
            and s["teacher"] in (teacher, "none")
        ):
            return s
    return None


# Student's t, two-sided 95 %, by degrees of freedom (n seeds − 1); beyond 10, 30 and 60
# the next row down is used, which only widens the interval.
_T95 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    30: 2.042,
    60: 2.000,
}


def mean_interval(mean: float | None, pop_std: float | None, n: int) -> tuple[float, float] | None:
    """The 95 % interval of a mean over ``n`` seeds (t-based), from the population std the
    summary keeps; None for fewer than 2 seeds."""
    if mean is None or pop_std is None or n < 2:
        return None
    df = n - 1
    t = _T95[max(k for k in _T95 if k <= df)]
    # t × sample std / √n, and the sample std is pop_std × √(n / df): t × pop_std / √df.
    half = t * pop_std / df**0.5
    return mean - half, mean + half


def _with_interval(s: dict[str, Any]) -> str:
    """The final mean with its 95 % interval over seeds, as the targets table shows it."""
    n = int(s.get("seeds") or 0)
    ci = mean_interval(s["final_norm_mean"], s.get("final_norm_std"), n)
    if ci is None:
        return f"{_fmt(s['final_norm_mean'])} (1 seed)" if n == 1 else _fmt(s["final_norm_mean"])
    return f"{_fmt(s['final_norm_mean'])} (95 % interval {ci[0]:.2f} to {ci[1]:.2f} over {n} seeds)"


def target_checks(data: GridData, method: str = "bc_pref") -> list[tuple[str, str, str]]:
    """(target, measured, verdict) for issue 5's targets on ``method``'s headline cell."""
    spec = data.spec
    teacher = "oracle" if "oracle" in spec.teachers else spec.teachers[0]
    regime = "few" if "few" in spec.regimes else spec.regimes[0]
    ours = _find(data.summary, method, regime, teacher, spec.labels)
    checks: list[tuple[str, str, str]] = []
    if ours is None:
        return [("BC + preferences at the headline budget", "not run yet", "–")]
    final = ours["final_norm_mean"]
    checks.append(("normalised return ≥ 0.9 (final round; the mean over seeds)", _with_interval(ours),
                   _verdict(final is not None and final >= 0.9)))  # fmt: skip
    checks.append(("… and > 1.0 (outdo the demonstrator)", _fmt(final), _verdict(final is not None and final > 1.0)))
    chosen = ours["selected_norm_mean"]
    if chosen is not None:
        checks.append(
            ("normalised return ≥ 0.9, the round's policy the learned reward picks (no true reward used)",
             f"{_fmt(chosen)} (rounds {ours['selected_rounds']})", _verdict(chosen >= 0.9)),
        )  # fmt: skip
    by_ppo = ours.get("ppo_picked_norm_mean")
    if by_ppo is not None:
        n, seeds = int(ours.get("ppo_picked_seeds") or 0), int(ours["seeds"])
        over = "" if n == seeds else f", over {n} of {seeds} seeds"
        checks.append(
            ("… the pick scored by the reward PPO trained on (the low fallen reward after a fall)",
             f"{_fmt(by_ppo)} (rounds {ours.get('ppo_picked_rounds', '')}{over})", _verdict(by_ppo >= 0.9)),
        )  # fmt: skip
    # A variant (bc_pref+lowlr) is held against its baselines' same variant (pref_only+lowlr:
    # the same PPO) where the grid has it, and against the plain baselines. For a variant of
    # a variant (bc_pref+lowlr+alive) the longest shared part counts (pref_only+lowlr).
    parts = method.split("+")[1:]
    peers: list[tuple[str, str]] = []
    for other, label in (("pref_only", "preferences only"), ("imitation", "the imitation peer")):
        for k in range(len(parts), 0, -1):
            variant = "+".join([other, *parts[:k]])
            if variant in METHODS and _find(data.summary, variant, regime, teacher, spec.labels) is not None:
                peers.append((variant, METHOD_LABELS.get(variant, variant)))
                label += " (its own PPO settings)" if other == "imitation" else " (SB3's PPO lr 3e-4)"
                break
        peers.append((other, label))
    for other, label in peers:
        peer = _find(data.summary, other, regime, teacher, spec.labels)
        if peer is None or peer["final_norm_mean"] is None:
            checks.append((f"≥ 1.3× {label}", "not run", "–"))
            continue
        base = peer["final_norm_mean"]
        if base > 0:
            ratio = final / base
            checks.append(
                (f"≥ 1.3× {label}", f"{_fmt(final)} vs {_fmt(base)} ({_fmt(ratio)}×)", _verdict(ratio >= 1.3))
            )
        else:  # a ratio to a return at or below a random policy's means nothing
            checks.append(
                (f"≥ 1.3× {label}", f"{_fmt(final)} vs {_fmt(base)} (at or below random)", _verdict(final > 0.1))
            )
    bc = _find(data.summary, "bc_only", regime, "none", 0)
    if bc is not None:
        checks.append(
            (
                "above BC only",
                f"{_fmt(final)} vs {_fmt(bc['final_norm_mean'])}",
                _verdict(final > bc["final_norm_mean"]),
            )
        )
    pref_method = peers[0][0]  # preferences only, the same variant where the grid has it
    pref = _find(data.summary, pref_method, regime, teacher, spec.labels)
    ours_l, pref_l = ours["labels_to_0.8"], (pref or {}).get("labels_to_0.8")
    measured = (
        f"{_fmt(ours_l, 0)} ({ours['reached_0.8']} seeds) vs {_fmt(pref_l, 0)} ({(pref or {}).get('reached_0.8', '–')})"
    )
    if ours_l is None:
        verdict = "missed (0.8 never reached)"
    elif pref_l is None:
        verdict = "met (preferences only never reached 0.8)" if pref else "–"
    else:
        verdict = _verdict(pref_l >= 2 * ours_l)
    checks.append((f"labels to reach 0.8: ≥ 2× fewer than {peers[0][1]}", measured, verdict))
    dip = ours["worst_vs_start_mean"]
    checks.append(
        ("dip after PPO starts (worst round ÷ BC's return; rounds below BC)",
         f"{_fmt(dip)}; {_fmt(ours['rounds_below_start_mean'], 1)} of {ours['rounds_done']} rounds", "reported"),
    )  # fmt: skip
    cpu, wall, ref = ours["cpu_time_s_mean"], ours["wall_time_s_mean"], ours.get("ref_cpu_time_s_mean")
    if ref is not None:
        # Held against the reference machine's speed (REFERENCE_PROBE_S): the target's
        # "here" is one machine kind, whose machines differed 3.9× per core by session.
        seeds = ours.get("ref_cpu_seeds") or 0
        if seeds == ours["seeds"]:
            measured = f"{ref / 60:.1f} CPU-min at the reference speed ({cpu / 60:.1f} CPU-min as measured)"
        else:
            measured = (f"{ref / 60:.1f} CPU-min at the reference speed, over the {seeds} of {ours['seeds']} seeds "
                        f"whose machine's speed was recorded ({cpu / 60:.1f} CPU-min as measured, all seeds)")  # fmt: skip
        checks.append(("one run under 25 min of one core", measured, _verdict(ref < 25 * 60)))
    elif cpu is not None:
        wall_text = f"{wall / 60:.1f} min wall on a shared machine; " if wall else ""
        measured = f"{cpu / 60:.1f} CPU-min ({wall_text}the machine's speed was not recorded)"
        checks.append(("one run under 25 min of one core", measured, _verdict(cpu < 25 * 60)))
    else:
        measured = f"{_fmt(wall / 60 if wall else None, 1)} min wall (CPU time not recorded; the machine was shared)"
        checks.append(("one run under 25 min of one core", measured, "not measured"))
    return checks


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


SUMMARY_TEXT = (
    "Final = the last round's normalised return, mean (± std) over seeds; late = the mean over seeds of each "
    "seed's mean over the last half of its rounds (6-10 of 10), which one round's collapse moves less than "
    "the final; best = the mean over seeds of each "
    "seed's best round; worst ÷ start = the worst round's return after PPO starts divided by round 0's "
    "(BC, or the random policy); labels to 0.8 = the median over seeds that reached 0.8 of the labels used by "
    "the first round at 0.8; corr = Pearson correlation of the learned reward with the true return on the "
    "last round's segments; picked = the normalised return of the round's policy that the final reward "
    "model scores best on deterministic roll-outs (the true reward plays no part in the choice); picked by "
    "PPO's reward = the same choice scored with the reward PPO trained on, which pays the run's low fallen "
    "reward from the step the true env would have ended the episode on (only where that can differ, and "
    "only in runs whose policies were on disk when the pick was made)."
)


def _ppo_picked(s: dict[str, Any]) -> str:
    """The pick by PPO's reward, with how many seeds made it where not all did."""
    n = int(s.get("ppo_picked_seeds") or 0)
    if not n:
        return "–"
    value = _fmt(s.get("ppo_picked_norm_mean"))
    return value if n == int(s["seeds"]) else f"{value} ({n} of {s['seeds']} seeds)"


def _summary_table(data: GridData) -> str:
    headers = ["method", "demos", "teacher", "labels", "seeds", "start", "final", "± std", "late", "best", "worst ÷ start",
               "labels to 0.8", "corr", "picked", "picked by PPO's reward", "CPU-min/run"]  # fmt: skip
    rows = [
        [METHOD_LABELS.get(s["method"], s["method"]), s["regime"], s["teacher"], s["label_budget"] or "–", s["seeds"],
         s["start_norm_mean"], s["final_norm_mean"], s["final_norm_std"], s.get("late_norm_mean"), s["best_norm_mean"],
         s["worst_vs_start_mean"],
         f"{_fmt(s['labels_to_0.8'], 0)} ({s['reached_0.8']})", s["final_corr_mean"], s["selected_norm_mean"],
         _ppo_picked(s), s["cpu_time_s_mean"] / 60 if s["cpu_time_s_mean"] else None]
        for s in data.summary
    ]  # fmt: skip
    return _table(headers, rows) if rows else "No cell has finished yet."


def _figure_lines(figures: dict[str, str], rel: str, only: Callable[[str], bool] = lambda name: True) -> list[str]:
    captions = {
        "fig3a_bc_loss": "BC loss per gradient step (the paper's Figure 3a).",
        "fig3b_reward_loss": "Reward model loss after each round's refit (the paper's Figure 3b).",
        "labels_sweep": "Final normalised return against the label budget.",
    }
    lines: list[str] = []
    for name, file in figures.items():
        if not only(name):
            continue
        caption = captions.get(name)
        if caption is None and name.startswith("fig4_"):
            _, regime, teacher = name.split("_", 2)
            caption = (
                f"Learning curves, {regime} demos, {teacher} teacher (the paper's Figure 4): mean ± std over seeds; "
                "dashed: the expert (1.0) and BC only."
            )
        lines += [f"![{caption}]({rel}/{file})", "", f"*{caption}*", ""]
    return lines


def _settings_lines(spec: GridSpec, data: GridData, commands: list[dict[str, Any]]) -> list[str]:
    lines = [
        f"- Machine: {commands[-1]['machine'] if commands else machine_description()}",
        f"- Cells finished: {sum(data.complete.values())} of {len(data.cells)}",
        f"- Env {spec.env_id}; {spec.steps:,} PPO env steps in {spec.rounds} rounds; {spec.labels} labels (headline)"
        + (f", sweep {', '.join(map(str, spec.sweep))} for {', '.join(spec.sweep_methods)}" if spec.sweep else "")
        + f"; seeds {', '.join(map(str, spec.seeds))}; {spec.eval_episodes} evaluation episodes per round "
        f"(episode seeds {EVAL_SEED}…)",
        f"- Normalised return = (R − R_random) / (R_expert − R_random) with R_expert = "
        f"{_fmt(data.ref['expert_return'], 1)} (bundled demos) and R_random = {_fmt(data.ref['random_return'], 1)} "
        "(uniform random actions, same episodes)",
        "- Demo regimes: " + "; ".join(f"`{k}` = {_regime_text(k)}" for k in spec.regimes),
        "- Teachers: " + "; ".join(f"`{t}` = {_teacher_text(t)}" for t in spec.teachers),
    ]
    if spec.overrides:
        lines.append(f"- Settings every cell of this grid overrides (`--set`): `{json.dumps(spec.overrides)}`")
    lines += ["", "Commands that produced these results:", "", "```"]
    seen = []
    for c in commands:
        if c["command"] not in seen:
            seen.append(c["command"])
    lines += seen or ["(none recorded)"]
    return lines + ["```", ""]


def _commands(root: Path) -> list[dict[str, Any]]:
    return json.loads((root / "commands.json").read_text()) if (root / "commands.json").exists() else []


def write_report(
    root: Path,
    doc: Path,
    *,
    title: str = "Results: the paper's comparison",
    others: Sequence[tuple[Path, Path]] = (),
) -> Path:
    """Aggregate ``root`` and write the Markdown report ``doc`` (plots beside it).

    ``others``: (results dir, its report) of grids on other envs. Each of their reports is
    written too, and ``doc`` gets a section for each with its settings, summary table and
    learning curves, and a link to its full report (each grid is aggregated once)."""
    lines = _report_lines(root, doc, title)[0]
    for other_root, other_doc in others:
        other_lines, spec, data, figures = _report_lines(other_root, other_doc, title)
        _write_doc(other_doc, other_lines)
        rel = os.path.relpath(other_doc.parent / (other_doc.stem + "-figures"), doc.parent)
        link = os.path.relpath(other_doc, doc.parent)
        lines += ["", f"## {spec.env_id}, {spec.steps:,} PPO steps ({other_root.name})", ""]
        lines += [f"The full report, with the per-round tables: [{link}]({link}).", ""]
        lines += _settings_lines(spec, data, _commands(other_root))
        lines += ["", _summary_table(data), ""]
        lines += _figure_lines(figures, rel, only=lambda name: name.startswith("fig4_"))
    _write_doc(doc, lines)
    return doc


def _write_doc(doc: Path, lines: list[str]) -> None:
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text("\n".join(lines) + "\n")


def _report_lines(root: Path, doc: Path, title: str) -> tuple[list[str], GridSpec, GridData, dict[str, str]]:
    """The report of the grid in ``root`` as ``doc``'s lines (its plots written beside
    ``doc``), with what they were made from."""
    spec = load_spec(root, known_methods_only=True)
    data = aggregate(spec, root)
    fig_dir = doc.parent / (doc.stem + "-figures")
    figures = write_plots(data, fig_dir)
    rel = fig_dir.name
    commands = _commands(root)
    lines = [
        f"# {title}",
        "",
        "Generated by `preflab bench report` from the CSV files under "
        f"`{_display_path(root)}` (`rounds.csv`, `summary.csv`); do not edit by hand, rerun the command.",
        "",
        f"- Generated: {_now()}",
        *_settings_lines(spec, data, commands),
    ]
    for method in spec.methods:
        if METHODS[method][0] == "bc_pref":
            lines += [f"## Targets: {METHOD_LABELS.get(method, method)} (headline budget)", ""]
            lines += [_table(["target", "measured", "verdict"], target_checks(data, method)), ""]
    lines += ["## Summary", "", SUMMARY_TEXT, "", _summary_table(data)]
    lines += ["", "## Figures", ""]
    lines += _figure_lines(figures, rel)
    lines += ["## Where the return fell, and what the reward model said", ""]
    lines += diagnostics(data) + [""]
    lines += ["## How far PPO moves the policy per update", ""]
    lines += ppo_update_table(data) + [""]
    lines += ["## Per round (mean over finished seeds)", ""]
    lines.append(_round_table(data))
    missing = [c for c, ok in data.complete.items() if not ok]
    if missing:
        lines += ["", f"## Not finished ({len(missing)} cells)", ""] + _missing_lines(missing)
    return lines, spec, data, figures


def diagnostics(data: GridData, drop: float = 0.2) -> list[str]:
    """For every seed of the preference methods: the rounds where the normalised return
    fell by more than ``drop`` from the round before, with the learned reward's
    correlation with the true return on that round's segments (the policy before the
    round's PPO) and the reward model's validation accuracy. A high correlation in a
    round whose PPO lost the return points at policy optimisation; a low one at the
    reward model."""
    falls: list[list[Any]] = []
    by_cell: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in data.rows:
        if METHODS.get(r["method"], ("",))[0] in ("bc_pref", "pref_only") and _row_complete(data, r):
            by_cell[(r["method"], r["regime"], r["teacher"], r["label_budget"], r["seed"])].append(r)
    for key, rows in sorted(by_cell.items(), key=lambda kv: (str(kv[0][0]), str(kv[0]))):
        rows.sort(key=lambda r: int(r["round"]))
        for prev, cur in itertools.pairwise(rows):
            a, b = _f(prev["normalized_return"]), _f(cur["normalized_return"])
            if a is not None and b is not None and a - b > drop:
                kl = _ppo_stats(data, cur).get(int(cur["round"]), {}).get("approx_kl")
                falls.append([METHOD_LABELS.get(key[0], key[0]), key[1], key[2], key[3], key[4], cur["round"], a, b,
                              _f(cur.get("return_corr")), _f(cur.get("reward_val_acc")), _f(kl)])  # fmt: skip
    if not falls:
        return [f"No finished preference run lost more than {drop} of normalised return from one round to the next."]
    corr = [f[8] for f in falls if f[8] is not None]
    high = sum(1 for c in corr if c >= 0.8)
    lines = [
        f"Rounds in which the normalised return fell by more than {drop} (corr: the learned reward's Pearson "
        "correlation with the true return on the segments the round was labelled on, i.e. the policy before the "
        "fall; val acc: the reward model's held-out accuracy after the round's fit; KL: the approximate KL "
        "divergence of the round's last PPO update, where recorded).",
        "",
        _table(
            ["method", "demos", "teacher", "labels", "seed", "round", "before", "after", "corr", "val acc", "KL"], falls
        ),
        "",
    ]
    if corr:
        lines.append(
            f"In {high} of these {len(corr)} falls the learned reward still ranked the policy's own segments well "
            f"(corr ≥ 0.8): " + ("most falls happened while the reward model was right about the policy it was "
                                 "fitted on, so they come from PPO moving the policy, not from a wrong reward on it."
                                 if high * 2 > len(corr) else
                                 "most falls came with a reward model that ranked the policy's segments poorly.")
        )  # fmt: skip
    return lines


def _ppo_stats(data: GridData, row: dict[str, Any]) -> dict[int, dict[str, str]]:
    """Round → the last PPO update's statistics (``ppo_stats.csv``; runs made before it
    was recorded have none)."""
    directory = data.cells.get(
        Cell(row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]), int(row["seed"]))
    )
    if directory is None:
        return {}
    return {int(r["round"]): r for r in _read_csv(directory / PPO_STATS_FILE)}


def ppo_update_table(data: GridData) -> list[str]:
    """Per method: how large the PPO updates were (``ppo_stats.csv`` of finished cells).

    SB3's approximate KL and clip fraction of each round's last update; healthy PPO runs
    keep the KL near 0.01-0.02 and clip 10-20 % of samples."""
    groups: dict[tuple, list[dict[int, dict[str, str]]]] = defaultdict(list)
    for cell, directory in data.cells.items():
        if data.complete.get(cell) and (directory / PPO_STATS_FILE).exists():
            stats = {int(r["round"]): r for r in _read_csv(directory / PPO_STATS_FILE)}
            groups[(cell.method, cell.regime, cell.teacher, cell.labels)].append(stats)
    if not groups:
        return ["No finished cell recorded PPO statistics (`ppo_stats.csv`; cells older than it have none)."]
    order = {m: i for i, m in enumerate(data.spec.methods)}
    rows = []
    for key in sorted(groups, key=lambda k: (order.get(k[0], 99), str(k))):
        runs = groups[key]

        def per_run(
            name: str, how: Callable[[list[float]], float], runs: list[dict[int, dict[str, str]]] = runs
        ) -> float | None:
            values = []
            for stats in runs:
                xs = [v for v in (_f(r.get(name)) for r in stats.values()) if v is not None]
                if xs:
                    values.append(how(xs))
            return _mean(values)

        final_std = _mean(_f(stats[max(stats)].get("std")) for stats in runs if stats)
        rows.append([
            METHOD_LABELS.get(key[0], key[0]), key[1], key[2], key[3] or "–", len(runs),
            per_run("approx_kl", lambda xs: float(np.median(xs))), per_run("approx_kl", max),
            per_run("clip_fraction", lambda xs: float(np.mean(xs))), final_std,
        ])  # fmt: skip
    return [
        "SB3's statistics of each round's last PPO update (`ppo_stats.csv`): approximate KL divergence between the "
        "policy that collected the roll-out and the updated one (median and maximum over rounds, mean over seeds), "
        "the share of samples whose probability ratio was clipped, and the action noise (std) after the last round. "
        "Healthy PPO runs keep the KL near 0.01-0.02 and clip 10-20 % of samples.",
        "",
        _table(
            ["method", "demos", "teacher", "labels", "seeds", "median KL", "max KL", "clip fraction", "final std"], rows
        ),
    ]


def _round_table(data: GridData) -> str:
    groups: dict[tuple, dict[int, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in data.rows:
        if _row_complete(data, r) and int(r["label_budget"]) in (0, data.spec.labels):
            groups[(r["method"], r["regime"], r["teacher"])][int(r["round"])].append(r)
    out = []
    for (method, regime, teacher), rounds in groups.items():
        for rnd, rs in sorted(rounds.items()):
            out.append(
                [METHOD_LABELS.get(method, method), regime, teacher, rnd, _mean(_f(r["env_steps"]) for r in rs),
                 _mean(_f(r["labels"]) for r in rs), _mean(_f(r["true_return_mean"]) for r in rs),
                 _mean(_f(r["normalized_return"]) for r in rs), _mean(_f(r.get("reward_val_acc")) for r in rs),
                 _mean(_f(r.get("return_corr")) for r in rs), len(rs)]
            )  # fmt: skip
    if not out:
        return "No cell has finished yet."
    for row in out:
        row[4] = f"{row[4]:,.0f}" if row[4] is not None else None
        row[5] = f"{row[5]:.0f}" if row[5] is not None else None
        row[6] = f"{row[6]:.0f}" if row[6] is not None else None
    return _table(["method", "demos", "teacher", "round", "env steps", "labels", "return", "normalised",
                   "reward val acc", "corr", "seeds"], out)  # fmt: skip


def _regime_text(regime: str) -> str:
    r = REGIMES[regime]
    if r.get("n_demo_segments"):
        return f"{r['n_demo_segments']} windows of {r['demo_segment_len']} expert steps"
    if not r.get("demo_episodes"):
        return "every transition of the bundled demos (what `preflab up` uses)"
    return f"{r['demo_episodes']} whole expert episodes"


def _teacher_text(teacher: str) -> str:
    name, params = TEACHERS[teacher]
    return name + (
        f" ({', '.join(f'{k}={v}' for k, v in params.items())})" if params else " (prefers the higher true return)"
    )


def _display_path(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _run_product_cell_main(directory: Path) -> int:
    """Entry point of one product-path cell's subprocess (``trainer.product_cell``)."""
    from trainer.product_cell import run_product_cell

    _exit_with_parent()
    _sample_speed(directory / SPEED_FILE)
    return run_product_cell(directory, json.loads((directory / "cell.json").read_text()))


def _run_baseline_cell_main(directory: Path) -> int:
    """Entry point of one plain SB3 PPO cell's subprocess (``trainer.baseline_ppo``)."""
    from trainer.baseline_ppo import BaselineConfig, BaselineRun

    _exit_with_parent()
    _sample_speed(directory / SPEED_FILE)
    settings = json.loads((directory / "cell.json").read_text())
    BaselineRun(BaselineConfig(**settings["config"]), directory, log=lambda line: print(line, flush=True)).run()
    return 0


_CELL_MAINS = {
    "run-cell": _run_cell_main,
    "run-product-cell": _run_product_cell_main,
    "run-baseline-cell": _run_baseline_cell_main,
}

if (
    __name__ == "__main__"
):  # python -m trainer.bench run-cell|run-product-cell|run-baseline-cell DIR (the grid's subprocesses)
    if len(sys.argv) == 3 and sys.argv[1] in _CELL_MAINS:
        sys.exit(_CELL_MAINS[sys.argv[1]](Path(sys.argv[2])))
    print(f"usage: python -m trainer.bench {'|'.join(_CELL_MAINS)} DIR", file=sys.stderr)
    sys.exit(2)
