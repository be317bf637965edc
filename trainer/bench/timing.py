"""How long a cell took, and on how fast a machine.

Each cell's ``timing.json`` keeps its wall and CPU seconds over all its starts, and the
machine's speed at each start (:func:`speed_probe`, sampled by the cell's own process), so
that "one run under 25 min of one core" is judged at the reference machine's speed
(``REFERENCE_PROBE_S``), not at whatever speed the session's machine had.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from trainer.files import atomic_write_bytes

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


def sample_speed(path: Path, every: float = SPEED_EVERY_S) -> Callable[[], None]:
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


def cell_speed(directory: Path, fallback: float | None) -> float | None:
    """The median of the speed samples the cell's process left (removed once read), else
    ``fallback``."""
    path = directory / SPEED_FILE
    try:
        samples = [float(x) for x in json.loads(path.read_text())]
        path.unlink()
    except (OSError, ValueError, TypeError):
        return fallback
    return float(np.median(samples)) if samples else fallback


def add_timing(directory: Path, *, wall: float, cpu: float, probe: float | None = None, partial: bool = False) -> None:
    """Wall and CPU seconds of a cell, summed over the starts it took (resumes included),
    and each start's CPU seconds with ``probe``, its machine's ``speed_probe()`` (None: not
    measured), so the report can scale each start to the reference speed.
    ``partial``: the cell had run before without being timed (its total is unknown)."""
    path = directory / TIMING_FILE
    data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {"wall_s": 0.0, "cpu_s": 0.0, "starts": 0}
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


def cpu_seconds(directory: Path, *, at_reference_speed: bool = False) -> float | None:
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


def wait_with_cpu(proc: subprocess.Popen[bytes]) -> tuple[int, float]:
    """Wait for ``proc``; its exit code and the CPU seconds (user + system) it used."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_utime + usage.ru_stime


def timestamp() -> str:
    """The time now (UTC, to the second, ISO 8601), as the grid records it."""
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


def wall_seconds(directory: Path) -> float | None:
    """The cell's wall-clock seconds over all its starts; None when unknown."""
    try:
        data = json.loads((directory / TIMING_FILE).read_text())
        return None if data.get("partial") else float(data["wall_s"])
    except (OSError, ValueError, KeyError):
        return None
