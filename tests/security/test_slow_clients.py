"""Slow and idle clients against a real server (``python -m app.server``, as deployed):
connections that never finish a request are closed at their deadline; a slow client that
keeps sending still gets its answer; the server answers others throughout."""

from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import httpx
import pytest

from tests.conftest import make_admin, start_server

pytestmark = pytest.mark.slow

HEAD_S, BODY_S = 2, 3
NEVER = 30  # "never closed": what uvicorn did without the deadlines


@pytest.fixture
def server(sqlite_url, tmp_path):
    srv = start_server(
        sqlite_url, tmp_path / "data", tmp_path / "uvicorn.log",
        PREFLAB_HEADER_TIMEOUT_S=str(HEAD_S), PREFLAB_BODY_TIMEOUT_S=str(BODY_S),
    )  # fmt: skip
    try:
        yield srv
    finally:
        srv.stop()


def _connect(url: str) -> socket.socket:
    parts = urlsplit(url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=NEVER)
    return sock


def _seconds_until_closed(sock: socket.socket) -> float:
    """Seconds until the server closes the connection without answering (fails if it answers)."""
    t0 = time.monotonic()
    try:
        data = sock.recv(4096)
    except TimeoutError:
        pytest.fail(f"the connection was still open after {NEVER} s")
    assert data == b"", f"the server answered instead of closing: {data[:80]!r}"
    return time.monotonic() - t0


def test_connections_that_never_finish_a_request_are_closed_and_others_are_served(server):
    silent = _connect(server.url)
    half_head = _connect(server.url)
    half_head.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    half_body = _connect(server.url)
    half_body.sendall(b"POST /api/v1/labels HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 200\r\n\r\n{\"assignment_id\": ")  # fmt: skip
    # While they hang, the server answers everyone else.
    assert httpx.get(server.url + "/healthz", timeout=5).status_code == 200
    for sock, deadline in ((silent, HEAD_S), (half_head, HEAD_S), (half_body, BODY_S)):
        assert _seconds_until_closed(sock) < deadline + 5
        sock.close()

    # A head trickled in a header line at a time still has to end by the deadline.
    trickle = _connect(server.url)
    trickle.sendall(b"GET /healthz HTTP/1.1\r\n")
    t0 = time.monotonic()
    closed = False
    while time.monotonic() - t0 < NEVER:
        try:
            trickle.sendall(b"X-Slow: 1\r\n")
        except OSError:
            closed = True
            break
        time.sleep(0.5)
    assert closed and time.monotonic() - t0 < HEAD_S + 5
    trickle.close()
    assert "Traceback" not in server.log_path.read_text()


def test_a_slow_body_that_keeps_coming_is_answered(server):
    admin = make_admin(server.database_url)
    body = b'{"name": "slow-upload", "env_id": "Hopper-v5", "description": "' + b"x" * 300 + b'"}'
    sock = _connect(server.url)
    sock.sendall(
        b"POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\n"
        b"Authorization: Bearer " + admin.encode() + b"\r\nContent-Length: %d\r\n\r\n" % len(body)
    )
    # Pauses shorter than the body deadline, for longer than it in all.
    for start in range(0, len(body), 80):
        sock.sendall(body[start : start + 80])
        time.sleep(BODY_S / 3)
    answer = b""
    while chunk := sock.recv(4096):
        answer += chunk
    sock.close()
    assert answer.startswith(b"HTTP/1.1 201"), answer[:200]
    assert b'"name":"slow-upload"' in answer
