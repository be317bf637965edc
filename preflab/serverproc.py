"""A real uvicorn serving preflab in a subprocess, for the tests and the benchmarks.

``start_uvicorn`` starts ``python -m app.server`` (uvicorn with its client deadlines) on a free
port of 127.0.0.1 and returns once ``GET /healthz`` answers 200 (``stop`` ends it), so that what is tested
and measured is the server as deployed: its own processes (``--workers``), real HTTP,
settings read from the environment. tests/conftest.py (``start_server``) and
benchmarks/_loadgen.py (``start_server``) both start their servers here; they differ only
in the environment and the options they pass. It lives in the product, not under tests/,
so that the benchmarks need not import the tests.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import httpx


def stop(proc: subprocess.Popen, grace_s: float = 15.0) -> None:
    """Stop a server process as a service manager would: SIGTERM (uvicorn finishes the
    requests it has), then SIGKILL if it is still there after ``grace_s``; returns once it
    has exited. A process that already exited is left as it is."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_uvicorn(
    env: Mapping[str, str],
    log_path: Path,
    *,
    workers: int = 1,
    access_log: bool = True,
    log_level: str = "warning",
    cwd: Path | None = None,
    timeout_s: float = 30.0,
) -> tuple[subprocess.Popen, str]:
    """Start uvicorn in a subprocess and wait until ``/healthz`` answers 200.

    ``env`` is the server's whole environment (``PREFLAB_DATABASE_URL``,
    ``PREFLAB_DATA_DIR``, ...); the database must already be migrated. The server's
    stdout and stderr are appended to ``log_path``. Returns (process, base URL such as
    ``http://127.0.0.1:PORT``). Raises RuntimeError with the log's tail if uvicorn exits,
    or does not answer within ``timeout_s`` (it is then killed). uvicorn's access log
    lines are INFO: they are written only with ``log_level="info"`` (or lower).
    """
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "app.server",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        log_level,
        "--workers",
        str(workers),
    ]
    if not access_log:
        cmd.append("--no-access-log")
    with open(log_path, "ab") as log:  # the child keeps its own descriptor
        proc = subprocess.Popen(cmd, env=dict(env), cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"uvicorn exited with {proc.returncode}; log: {log_path.read_text()[-2000:]}")
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass  # not listening yet
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"uvicorn did not answer within {timeout_s:g} s; log: {log_path.read_text()[-2000:]}")
