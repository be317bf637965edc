"""The grid on a Ray cluster (``trainer.bench.on_ray``): a cluster of two nodes started on
this machine, a driver killed outright half-way (kill -9), the same command again, and
every cell run to its end exactly once, on both nodes, with this checkout's code; and
the message when Ray is not installed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.trainer.bench.grid_support import TINY, cell_processes, csv_rows, flat_text, run_bench
from trainer.bench.cells import cell_dir, is_complete
from trainer.bench.grid import load_spec

REPO_ROOT = Path(__file__).resolve().parents[3]
SEEDS = (0, 1, 2, 3)
START_LINE = re.compile(r"^--- \S+ start on .* \(Ray node (\w+)\), code (\S+)$", re.M)


@pytest.fixture
def two_node_cluster(tmp_path, monkeypatch):
    """Two Ray nodes of one CPU each on this machine, started away from the repository and
    without PYTHONPATH, as a cluster's nodes are: their workers find preflab's code only
    if the driver sends it (and would otherwise import whatever else is installed)."""
    from ray.cluster_utils import Cluster

    monkeypatch.delenv("PYTHONPATH", raising=False)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.chdir(tmp_path)
    node = {"num_cpus": 1, "memory": 2 * 1024**3, "object_store_memory": 100 * 1024**2}
    # Ray's nodes, started in this process, install their own SIGINT/SIGTERM handlers:
    # put the test process's back, or later tests (and pytest's Ctrl-C) see Ray's.
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    cluster = Cluster(initialize_head=True, head_node_args=node, enable_token_auth=False)
    try:
        cluster.add_node(**node)
        cluster.wait_for_nodes()
        yield cluster
    finally:
        cluster.shutdown()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _driver(out: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """`preflab bench paper` started from another directory with this checkout on its
    PYTHONPATH: neither the nodes nor the driver's working directory lead to the code."""
    at = TINY.index("--seeds")
    args = [*TINY[:at], "--seeds", ",".join(map(str, SEEDS)), *TINY[at + 2 :]]
    cmd = [sys.executable, "-m", "preflab", "bench", "paper", "--out", str(out), *args, "--methods", "bc_only",
           *extra]  # fmt: skip
    environ = os.environ | {"PYTHONPATH": str(REPO_ROOT)} | (env or {})
    return subprocess.Popen(
        cmd, cwd=out.parent, env=environ, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _cells(out: Path) -> list[Path]:
    spec = load_spec(out)
    return [cell_dir(out, spec, cell) for cell in spec.cells()]


def _finished(out: Path) -> list[Path]:
    """The cells whose run is over and timed (the task's last step)."""
    if not (out / "grid.json").exists():
        return []
    return [d for d in _cells(out) if is_complete(d, 2, "bc_only") and (d / "timing.json").exists()]


def _starts(directory: Path) -> list[tuple[str, str]]:
    """(Ray node, code directory) of each start of the cell, from its ``run.log``."""
    log = directory / "run.log"
    return START_LINE.findall(log.read_text()) if log.exists() else []


def test_a_grid_killed_half_way_on_a_two_node_cluster_resumes_and_runs_every_cell_once(two_node_cluster, tmp_path):
    out = tmp_path / "grid"
    address = two_node_cluster.address
    first = _driver(out, "--address", address)
    deadline = time.monotonic() + 150
    while not _finished(out):
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()[0]
        time.sleep(0.2)
    os.kill(first.pid, signal.SIGKILL)
    first.communicate(timeout=30)

    # Ray ends a dead driver's tasks, and each task's cell process ends with it.
    deadline = time.monotonic() + 30
    while cell_processes(out) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert cell_processes(out) == [], "a cell outlived its killed driver"
    cells = _cells(out)
    done_before = {d: (d / "metrics.csv").read_text() for d in cells if is_complete(d, 2, "bc_only")}
    starts_before = {d: len(_starts(d)) for d in cells}
    assert 1 <= len(done_before) < len(SEEDS)

    again = _driver(out, env={"RAY_ADDRESS": address})  # the cluster named the other way
    output = again.communicate(timeout=240)[0]
    assert again.returncode == 0, output
    assert f"{len(done_before)} finished, {len(SEEDS) - len(done_before)} to run" in output
    assert "on the Ray cluster at" in output

    nodes = {node.node_id[:12] for node in two_node_cluster.list_all_nodes()}
    assert len(nodes) == 2
    seen_nodes = set()
    for directory in cells:
        assert is_complete(directory, 2, "bc_only"), directory
        assert [r["round"] for r in csv_rows(directory / "metrics.csv")] == ["0"]
        starts = _starts(directory)
        assert {code for _, code in starts} == {str(REPO_ROOT)}  # this checkout's code, not another install's
        seen_nodes |= {node for node, _ in starts}
        if directory in done_before:  # finished: never started again
            assert len(starts) == starts_before[directory] == 1
            assert (directory / "metrics.csv").read_text() == done_before[directory]
        else:  # cut off or never started: started once more, and timed once, to its end
            assert len(starts) == starts_before[directory] + 1
            assert json.loads((directory / "timing.json").read_text())["starts"] == 1
    assert seen_nodes == nodes
    assert {r["seeds"] for r in csv_rows(out / "summary.csv")} == {str(len(SEEDS))}


def test_without_ray_the_grid_says_how_to_install_it_and_runs_nothing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "grid"
    result = run_bench(out, "--methods", "bc_only")
    assert result.exit_code == 1
    assert "pip install 'preflab[cluster]'" in result.output
    assert not (out / "grid.json").exists()
    dry = run_bench(out, "--methods", "bc_only", "--dry-run")  # listing the cells needs no Ray
    assert dry.exit_code == 0 and "would run bc_only few seed 0" in dry.output


def test_a_cluster_address_nothing_answers_at_is_refused_before_anything_is_written(tmp_path):
    import socket

    with socket.socket() as s:  # a port nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "grid"
    start = time.monotonic()
    result = run_bench(out, "--methods", "bc_only", "--address", f"127.0.0.1:{port}")
    assert result.exit_code == 2
    assert f"no Ray cluster answers at '127.0.0.1:{port}'" in flat_text(result)
    assert time.monotonic() - start < 30  # not Ray's minutes of retries
    assert not (out / "grid.json").exists()
