"""Helpers shared by the load benchmarks (bench_server.py, bench_load.py) and their tests.

A real uvicorn in a subprocess, a throw-away PostgreSQL database, percentiles, and the
CPU accounting the benchmark pages report. Nothing here knows about labelling.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from preflab.serverproc import start_uvicorn  # noqa: E402

PG_ADMIN_URL = os.environ.get("PREFLAB_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def start_server(
    url: str, data_dir: Path, log: Path, workers: int = 1, **env_extra: str
) -> tuple[subprocess.Popen, str]:
    """uvicorn on ``url`` (``preflab.serverproc.start_uvicorn``, as tests/conftest.py starts it,
    without access logs); waits for /healthz. Returns (process, base URL)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PREFLAB_DATABASE_URL=url, PREFLAB_DATA_DIR=str(data_dir), PREFLAB_DEV="1",
               PREFLAB_SECRET="bench-secret", **env_extra)
    return start_uvicorn(env, log, workers=workers, access_log=False, cwd=ROOT)


@contextmanager
def fresh_postgres(prefix: str = "preflab_bench") -> Iterator[str]:
    """A brand-new PostgreSQL database on 127.0.0.1:5432 (trust auth), dropped afterwards."""
    import psycopg

    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = PG_ADMIN_URL.replace("+psycopg", "")
    with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"{PG_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def calibrate() -> float:
    """Milliseconds for a fixed pure-Python loop: how fast (and how shared) this CPU is right now."""
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        best = min(best, time.perf_counter() - t)
    return best * 1000


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system) of a process and its children (uvicorn workers), from /proc."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return 0.0
    for p in [pid] + [int(c) for c in children]:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def client_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def pct(values: list[float], q: float) -> float:
    """The q-quantile of ``values`` (seconds) in milliseconds; nan when empty."""
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))] * 1000


def machine() -> str:
    return f"{platform.node()}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}"
