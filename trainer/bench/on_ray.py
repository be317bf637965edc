"""The grid's cells as Ray tasks: a local Ray started for the grid (``--jobs`` CPUs), or an
existing cluster (``--address``, or ``RAY_ADDRESS``). Each task runs one cell
(:func:`trainer.bench.cell_task.run_cell`) on whichever node Ray chose, declaring what
a cell holds (one CPU, its memory) so that a cluster packs them.

Ray is optional (``pip install 'preflab[cluster]'``): it is imported here only, when a
grid runs. The workers import this repository's code (the task's function, then the
cell's process) from ``REPO_ROOT``, which the job's runtime environment puts on their
``PYTHONPATH``: on a cluster, the repository and the results directory must be at the
same paths on every node (a shared filesystem), as ``docs/benchmarks.md`` says.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trainer.bench.cell_task import REPO_ROOT, CellResult, run_cell
from trainer.bench.cells import cell_dir, cell_settings, describe_cell
from trainer.bench.grid import Cell, GridSpec

Log = Callable[[str], None]

GIB = 1024**3
CELL_MEMORY = {"run": 1 * GIB, "sb3_ppo": 1 * GIB, "product": 2 * GIB, "imitation": 2 * GIB}
"""The memory a cell declares, by kind. A tiny BC-only cell peaks at 0.46 GB (its
process's maximum RSS); a product cell is three processes (server, worker, teacher) and
the peer a torch of its own."""

RETRIES = 2
"""Times Ray reruns a cell whose worker or node died (not one whose process failed): the
rerun resumes from what the cell's directory holds."""


class RayMissing(RuntimeError):
    """The grid needs Ray and it is not installed."""


class NoCluster(ValueError):
    """Nothing answers at the cluster address the grid was given."""


def require_ray() -> Any:
    """The ``ray`` module; :class:`RayMissing` when it is not installed."""
    try:
        import ray
    except ImportError:
        raise RayMissing(
            "the grid runs its cells on Ray, which is not installed here: pip install 'preflab[cluster]'"
        ) from None
    return ray


def _cell_task(spec: GridSpec, root: str, cell: Cell) -> CellResult:
    """What a Ray worker runs: one cell, its node named in ``run.log``."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    return run_cell(spec, Path(root), cell, where=f"{os.uname().nodename} (Ray node {node[:12]})")


def run_on_ray(
    spec: GridSpec, root: Path, todo: list[Cell], *, jobs: int, address: str | None, log: Log
) -> list[CellResult]:
    """Run the cells ``todo`` of ``spec`` under ``root`` as Ray tasks; their results as
    they finish. Ctrl-C or SIGTERM cancels the tasks (each ends its cell's process) and
    raises KeyboardInterrupt; a killed driver's tasks are ended by Ray itself."""
    ray = preflight(address)
    # Ray sets its own SIGTERM handler (sys.exit) on init: the caller's comes back after.
    previous = signal.getsignal(signal.SIGTERM)
    try:
        _connect(ray, jobs, address)
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        log(f"running {len(todo)} cells on {where} ({int(ray.cluster_resources().get('CPU', 0))} CPUs)")
        task = ray.remote(_cell_task)
        memory = {cell: CELL_MEMORY[cell_settings(spec, cell)["kind"]] for cell in todo}
        _warn_if_no_node_fits(ray, set(memory.values()), log)
        refs = {
            task.options(num_cpus=1, memory=memory[cell], max_retries=RETRIES).remote(
                spec, str(root.resolve()), cell
            ): cell
            for cell in todo
        }
        _sigterm_interrupts()
        return _collect(ray, refs, root, spec, log)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _connect(ray: Any, jobs: int, address: str | None) -> None:
    runtime_env = {"env_vars": {"PYTHONPATH": str(REPO_ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}}
    quiet: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address:
        ray.init(address=address, runtime_env=runtime_env, **quiet)
    else:
        # "local": a Ray of its own for this grid, never one found running on the machine.
        ray.init(address="local", num_cpus=jobs, include_dashboard=False, runtime_env=runtime_env, **quiet)


def preflight(address: str | None) -> Any:
    """The ``ray`` module, once it is sure the grid can start: Ray is installed
    (:class:`RayMissing`) and something answers at ``address`` (:class:`NoCluster`)."""
    ray = require_ray()
    if address:
        _check_reachable(address)
    return ray


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse an address nothing answers at (``ray.init`` would retry for many minutes)."""
    if address == "auto":
        return
    host, _, port = address.split("://")[-1].rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except (OSError, ValueError):
        raise NoCluster(
            f"no Ray cluster answers at {address!r}: give its head's host:port (`ray start --head` prints it), "
            "or leave --address and RAY_ADDRESS unset to run on this machine"
        ) from None


def _warn_if_no_node_fits(ray: Any, needs: set[int], log: Log) -> None:
    """Say so when no node has the CPU and memory a cell declares (Ray would wait for one,
    which an autoscaler may add, or nothing ever will)."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    for memory in sorted(needs):
        if not any(r.get("CPU", 0) >= 1 and r.get("memory", 0) >= memory for r in nodes):
            log(f"warning: no node of the cluster has 1 CPU and {memory / GIB:.1f} GiB of memory for a cell; "
                "such cells wait until one joins")  # fmt: skip


def _collect(ray: Any, refs: dict[Any, Cell], root: Path, spec: GridSpec, log: Log) -> list[CellResult]:
    """Wait for every task, logging each cell as it ends; Ctrl-C cancels those left."""
    results: list[CellResult] = []
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                cell = refs[ref]
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    # The task itself died (its node lost more than RETRIES times, a worker crash).
                    directory = cell_dir(root, spec, cell)
                    result = CellResult(cell, directory, "failed", message=str(exc),
                                        notes=[f"FAILED {describe_cell(cell)} (Ray: {exc}) — see {directory / 'run.log'}"])  # fmt: skip
                for note in result.notes:
                    log(note)
                if result.status == "ran":
                    log(f"done  {describe_cell(cell)} in {result.seconds:.0f}s")
                results.append(result)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        log("interrupted: run the same command again to resume")
        raise
    return results


def _sigterm_interrupts() -> None:
    """Have SIGTERM raise KeyboardInterrupt in the main thread (only there can a handler be
    set), so that ``kill`` stops the grid as Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        return

    def interrupt(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
