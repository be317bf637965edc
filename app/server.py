"""How the server runs under uvicorn: the app, and deadlines for slow or idle clients.

uvicorn closes a connection that sits idle *between* requests (``--timeout-keep-alive``)
but not one that never finishes a request: a client that connects and sends nothing, or
sends half a request head, or stops in the middle of a body, holds a connection (and, for
a body, a request task) for ever, so a few hundred of them starve the server. With
``SlowClientDeadlines`` as uvicorn's HTTP protocol:

- **head**: the request line and headers must arrive within ``PREFLAB_HEADER_TIMEOUT_S``
  of the connection opening (or, on a kept-alive connection, of the request's first byte);
- **body**: a request body may pause at most ``PREFLAB_BODY_TIMEOUT_S`` between two
  pieces;
- **keep-alive**: an idle kept-alive connection closes after ``PREFLAB_KEEP_ALIVE_S``.

A connection past its deadline is closed; nothing the app has not received is acted on.
Time the app itself takes (a long export) is never limited.

``python -m app.server --host H --port P [--workers N] [--log-level L] [--no-access-log]``
runs the server this way (what ``preflab serve`` and the tests do).
"""

from __future__ import annotations

import argparse
import asyncio
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from app.settings import get_settings


class SlowClientDeadlines(HttpToolsProtocol):
    """uvicorn's httptools protocol with the head and body deadlines above."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        settings = get_settings()
        self._head_s, self._body_s = settings.header_timeout_s, settings.body_timeout_s
        self._deadline: asyncio.TimerHandle | None = None
        self._head_started = False

    def _arm(self, seconds: float) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(seconds, self._too_slow)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _too_slow(self) -> None:
        self._deadline = None
        if not self.transport.is_closing():
            self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]  # as uvicorn types it
        super().connection_made(transport)
        self._arm(self._head_s)  # a connection that never sends a byte

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if not self._head_started:  # the first request's deadline runs from the connection
            self._head_started = True
            if self._deadline is None:
                self._arm(self._head_s)
        else:  # a later request on a kept-alive connection: from its first byte
            self._arm(self._head_s)

    def on_headers_complete(self) -> None:
        super().on_headers_complete()
        self._disarm()
        if self._expects_body():
            self._arm(self._body_s)

    def on_body(self, body: bytes) -> None:
        super().on_body(body)
        if self._deadline is not None:
            self._arm(self._body_s)

    def on_message_complete(self) -> None:
        self._disarm()
        super().on_message_complete()

    def _expects_body(self) -> bool:
        for name, value in self.headers:
            if name == b"content-length":
                return value.strip() not in (b"", b"0")
            if name == b"transfer-encoding":
                return True
        return False


def run(
    host: str, port: int, *, workers: int = 1, log_level: str = "info", access_log: bool = True,
    keep_alive_s: float | None = None,
) -> None:  # fmt: skip
    """Serve ``app.main:app_factory`` with the deadlines above (blocks until stopped)."""
    import uvicorn

    keep_alive = get_settings().keep_alive_s if keep_alive_s is None else keep_alive_s
    uvicorn.run(
        "app.main:app_factory", factory=True, host=host, port=port, workers=workers, log_level=log_level,
        access_log=access_log, http=SlowClientDeadlines,
        # uvicorn annotates this int, but uses it as a call_later delay: fractions of a second work.
        timeout_keep_alive=keep_alive,  # type: ignore[arg-type]
    )  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m app.server", description="Run preflab's server under uvicorn.")
    parser.add_argument("--host", default=None)
    parser.add_argument("--port", type=int, default=None)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--no-access-log", action="store_true")
    args = parser.parse_args(argv)
    settings = get_settings()
    run(args.host or settings.host, args.port or settings.port, workers=args.workers, log_level=args.log_level,
        access_log=not args.no_access_log)  # fmt: skip


if __name__ == "__main__":
    main()
