"""Keeps credentials out of log lines: sign-in links, ``token=`` parameters, bearer headers.

``install_log_redaction()`` wraps the process's log record factory, so every record any
logger creates (uvicorn's access log, ``uvicorn.error``, ``preflab.*``, libraries) has
its message, its string arguments and its exception text redacted before any handler
or formatter sees it. The record keeps its shape (uvicorn's access formatter unpacks
the five arguments), only the secret parts change:

- ``/t/<token>`` (the sign-in link, at any path prefix) → ``/t/[redacted]``;
- ``token=…``, ``access_token=…`` in a query or form → ``token=[redacted]``;
- ``Bearer <token>`` → ``Bearer [redacted]``;
- the query of a study link, ``/s/<slug>?PROLIFIC_PID=…`` → ``/s/<slug>?[redacted]``: with
  the link, a platform's participant id signs in as that participant (app/studies/).

``create_app`` installs it, so it holds in every server process, ``--workers`` included.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Mapping
from typing import Any

REDACTED = "[redacted]"

_PATTERNS = (
    (re.compile(r"(/t/)[^/?#\s\"']+"), r"\1" + REDACTED),
    (re.compile(r"((?<![A-Za-z0-9_])(?:access_)?token=)[^&#\s\"']+", re.IGNORECASE), r"\1" + REDACTED),
    (re.compile(r"(\bBearer\s+)[^\s\"',]+", re.IGNORECASE), r"\1" + REDACTED),
    (re.compile(r"(/s/[A-Za-z0-9_-]+\?)[^#\s\"']+"), r"\1" + REDACTED),
)
_MAYBE = re.compile(r"/t/|/s/|token=|bearer", re.IGNORECASE)

_lock = threading.Lock()
_installed = False


def redact(text: str) -> str:
    """``text`` with every credential it carries replaced by ``[redacted]``."""
    if not _MAYBE.search(text):
        return text
    for pattern, replacement in _PATTERNS:
        text = pattern.sub(replacement, text)
    return text


def _redact_value(value: Any) -> Any:
    return redact(value) if isinstance(value, str) else value


def redact_record(record: logging.LogRecord) -> logging.LogRecord:
    """Redact a record in place: its message, arguments and exception text."""
    if isinstance(record.msg, str):
        record.msg = redact(record.msg)
    args = record.args
    if isinstance(args, tuple):
        record.args = tuple(_redact_value(a) for a in args)
    elif isinstance(args, Mapping):
        record.args = {k: _redact_value(v) for k, v in args.items()}
    if record.exc_info and not record.exc_text:
        # Formatters reuse exc_text when it is set; a traceback's messages can hold a URL.
        record.exc_text = redact(logging.Formatter().formatException(record.exc_info))
    return record


def install_log_redaction() -> None:
    """Redact every log record this process creates from now on (idempotent)."""
    global _installed
    with _lock:
        if _installed:
            return
        make = logging.getLogRecordFactory()

        def redacting_factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
            return redact_record(make(*args, **kwargs))

        logging.setLogRecordFactory(redacting_factory)
        _installed = True
