"""Error handlers for failures that are not the caller's bug: out-of-range numbers, a database that is down.

Without them these reach the client as a bare ``500 Internal Server Error`` and a
traceback in the log, which tells neither side what to do. With them:

- a number too large for an id column (``/experiments/99999999999999999999``) is a
  **422** naming the problem (SQLite's driver raises ``OverflowError`` while binding it,
  PostgreSQL ``NumericValueOutOfRange`` past 32 bits);
- a validation error whose input cannot be written as JSON (a lone surrogate, NaN) is
  still the **422** FastAPI would send, with that input shown escaped;
- a JSON body holding NaN, an infinity, an overlong number, a lone surrogate, NUL or
  deep nesting, or a query string holding NUL, is a **422** before any route sees it
  (``app.input_guard``);
- a database that cannot be reached or dropped the connection (PostgreSQL restarting,
  a connection killed by an operator, SQLite's lock held past the busy timeout) is a
  **503** with ``Retry-After``: the request changed nothing (its transaction rolled
  back) and repeating it is safe. The pool's ``pre_ping`` replaces dead connections,
  so the next request after the database is back succeeds.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from app.labelling import LabelError, Unprocessable

log = logging.getLogger("preflab.errors")

RETRY_AFTER_S = 2


def _unavailable(reason: str) -> JSONResponse:
    return JSONResponse(
        {"detail": f"The database is unavailable right now ({reason}); nothing was changed. Retry in a few seconds."},
        status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


def _out_of_range(reason: str) -> JSONResponse:
    # The shape of FastAPI's own 422 (a list of {loc, msg, type}), as the schema promises.
    error = {
        "loc": ["request"],
        "msg": f"A number in the request is out of range ({reason}); ids are positive and fit in 32 bits.",
        "type": "int_out_of_range",
    }
    return JSONResponse({"detail": [error]}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


def unprocessable(loc: tuple[str, ...], msg: str) -> RequestValidationError:
    """For a route to raise: a 422 in FastAPI's own shape (``detail``: a list of {loc, msg,
    type}), the one the OpenAPI schema promises for every 422."""
    return RequestValidationError([{"loc": loc, "msg": msg, "type": "value_error"}])


def _json_safe(value: Any, depth: int = 0, cut: int = 2000) -> Any:
    """``value`` with what JSON cannot carry made printable: lone surrogates escaped,
    non-finite numbers as text, text past ``cut`` characters cut, deep structures summarised."""
    if isinstance(value, str):
        text = value.encode("utf-8", "backslashreplace").decode("utf-8")
        return text if len(text) <= cut else text[:cut] + "…"
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if value is None or isinstance(value, (bool, int)):
        return value
    if depth >= 8:
        return "…"
    if isinstance(value, dict):
        return {str(_json_safe(k, depth + 1, cut)): _json_safe(v, depth + 1, cut) for k, v in list(value.items())[:50]}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v, depth + 1, cut) for v in list(value)[:50]]
    return _json_safe(str(value), depth + 1, cut)


def _is_connection_problem(exc: DBAPIError) -> bool:
    if exc.connection_invalidated or isinstance(exc, OperationalError):
        return True
    # psycopg reports a backend killed mid-query (pg_terminate_backend, a restart) as
    # AdminShutdown, an OperationalError subclass on the DBAPI side.
    orig = getattr(exc, "orig", None)
    return orig is not None and type(orig).__name__ in {"AdminShutdown", "OperationalError", "InterfaceError"}


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers on ``app`` (called by ``create_app``)."""

    from app.input_guard import InputGuardMiddleware

    # Added last, so it runs first: a JSON body is checked before anything reads it
    # (bodies over the size limit pass through to the 413 of BodySizeLimitMiddleware).
    app.add_middleware(InputGuardMiddleware, max_body_bytes=app.state.settings.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own 422, but its default handler fails (a 500) when the rejected input
        # holds what JSON cannot encode.
        try:
            errors = jsonable_encoder(exc.errors())
        except Exception:  # noqa: BLE001 - an input jsonable_encoder cannot take apart
            errors = [{k: str(v) for k, v in e.items()} for e in exc.errors()]
        # The rejected input is echoed back, cut short; the messages whole.
        errors = [{k: _json_safe(v, cut=200 if k == "input" else 2000) for k, v in e.items()} for e in errors]
        return JSONResponse({"detail": errors}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(LabelError)
    async def _label(_request: Request, exc: LabelError) -> JSONResponse:
        # A refused answer, change or undo (app/labelling.py): its status, its message and,
        # where set, a code a client acts on (e.g. keep an answer while paused).
        if isinstance(exc, Unprocessable):
            return JSONResponse(
                {"detail": [{"loc": list(exc.loc), "msg": exc.message, "type": "value_error"}]},
                status_code=exc.status_code,
            )
        body: dict[str, str] = {"detail": exc.message}
        if exc.code:
            body["code"] = exc.code
        return JSONResponse(body, status_code=exc.status_code)

    @app.exception_handler(OverflowError)
    async def _overflow(_request: Request, exc: OverflowError) -> JSONResponse:
        return _out_of_range(str(exc))

    @app.exception_handler(DBAPIError)
    async def _dbapi(_request: Request, exc: DBAPIError) -> JSONResponse:
        if type(getattr(exc, "orig", None)).__name__ == "NumericValueOutOfRange":
            return _out_of_range("too large for the database column")
        if not _is_connection_problem(exc):
            raise exc
        log.warning("database unavailable: %s", str(exc).splitlines()[0])
        return _unavailable("connection failed or was lost")

    # The token lookup (app.api.deps._lookup) runs on a raw pooled DBAPI connection for
    # speed, so its errors arrive unwrapped by SQLAlchemy: the drivers' own classes.
    import sqlite3

    raw_errors: list[type[Exception]] = [sqlite3.OperationalError]
    try:
        import psycopg

        raw_errors.append(psycopg.OperationalError)
    except ImportError:  # SQLite-only install
        pass

    async def _raw_dbapi(_request: Request, exc: Exception) -> JSONResponse:
        log.warning("database unavailable: %s", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return _unavailable("connection failed or was lost")

    for cls in raw_errors:
        app.add_exception_handler(cls, _raw_dbapi)

    @app.exception_handler(PoolTimeoutError)
    async def _pool_timeout(_request: Request, exc: PoolTimeoutError) -> JSONResponse:
        log.warning("database pool exhausted: %s", exc)
        return _unavailable("no free connection")

    @app.exception_handler(TimeoutError)
    async def _lock_timeout(_request: Request, exc: TimeoutError) -> JSONResponse:
        # app.db.Database.session raises this when the in-process SQLite write lock is
        # not free within the busy timeout.
        log.warning("database busy: %s", exc)
        return _unavailable("busy")
