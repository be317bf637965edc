"""Strict input: what Python's parsers accept but nothing downstream can store or send.

``json.loads`` takes ``NaN`` and ``Infinity``, turns ``1e400`` into infinity, reads
``"\\ud800"`` as a lone surrogate (not Unicode: neither the database nor the response
can encode it), and recurses into any depth of nesting; PostgreSQL refuses text holding
NUL, from a JSON string or a query string alike. Each reached a route or the error
handler as a 500. ``InputGuardMiddleware`` checks the query string and reads a JSON
request body once before the app does, and answers **422** in FastAPI's own shape,
naming the problem, when either holds any of these; nothing reaches a route, so nothing
is stored.

Bodies over the size limit pass through unread: the body-size middleware inside answers
those with 413.
"""

from __future__ import annotations

import json
import math
from typing import Any

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

MAX_DEPTH = 32  # nesting of objects and arrays; the API's deepest body (a config) needs 3
MAX_NUMBER_CHARS = 40  # digits of one number literal (a float64 needs at most 24)


class BodyProblem(ValueError):
    """What is wrong with a JSON body, in words for the client."""


def _reject_constant(name: str) -> Any:
    raise BodyProblem(f"{name} is not a number JSON allows; send a finite number or null")


def _finite_float(text: str) -> float:
    if len(text) > MAX_NUMBER_CHARS:
        raise BodyProblem(f"a number of {len(text):,} characters is too long (at most {MAX_NUMBER_CHARS})")
    value = float(text)
    if not math.isfinite(value):
        raise BodyProblem(f"{text} is out of range for a 64-bit float; send a finite number")
    return value


def _short_int(text: str) -> int:
    if len(text) > MAX_NUMBER_CHARS:
        raise BodyProblem(f"a number of {len(text):,} digits is too long (at most {MAX_NUMBER_CHARS})")
    return int(text)


def _check_text(text: str) -> None:
    if "\x00" in text:
        raise BodyProblem("a text holds a NUL character (\\u0000), which no field takes")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        shown = text.encode("utf-8", "backslashreplace").decode("ascii", "backslashreplace")[:60]
        raise BodyProblem(f'the text "{shown}" holds a lone UTF-16 surrogate, which is not Unicode') from None


def _walk(value: Any, depth: int = 0) -> None:
    if depth > MAX_DEPTH:
        raise BodyProblem(f"the body is nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, str):
        _check_text(value)
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_text(key)
            _walk(item, depth + 1)
    elif isinstance(value, list):
        for item in value:
            _walk(item, depth + 1)


def body_problem(body: bytes) -> str | None:
    """Why ``body`` is not strict JSON, or None if it is (or is not JSON at all, which
    FastAPI's own parsing then reports)."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"the body is not UTF-8 (byte {exc.start} is {body[exc.start : exc.start + 1]!r})"
    try:
        value = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float, parse_int=_short_int)
    except BodyProblem as exc:
        return str(exc)
    except RecursionError:
        return f"the body is nested deeper than {MAX_DEPTH} levels"
    except ValueError:
        return None  # malformed JSON: FastAPI answers that itself
    try:
        _walk(value)
    except BodyProblem as exc:
        return str(exc)
    return None


def _is_json(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            kind = value.split(b";", 1)[0].strip().lower()
            return kind == b"application/json" or kind.endswith(b"+json")
    return False


def declared_length(scope: Scope) -> int | None:
    """The request's Content-Length, or None (absent or not a number)."""
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def _refuse(loc: str, problem: str) -> JSONResponse:
    error = {"loc": [loc], "msg": problem, "type": "json_invalid" if loc == "body" else "value_error"}
    return JSONResponse({"detail": [error]}, status_code=422)


class InputGuardMiddleware:
    """Answers 422 to a query string holding NUL, and to a JSON body that holds NaN, an
    infinity, an overlong number, a lone surrogate, NUL or deep nesting, before any route
    sees them."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        query = scope.get("query_string", b"") if scope["type"] == "http" else b""
        if b"%00" in query or b"\x00" in query:
            await _refuse("query", "A query parameter holds a NUL character (%00), which no parameter takes.")(
                scope, receive, send
            )
            return
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH") or not _is_json(scope):
            await self.app(scope, receive, send)
            return
        declared = declared_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            await self.app(scope, receive, send)  # the size limit inside answers 413 unread
            return
        messages: list[Message] = []
        size, complete = 0, False
        while size <= self.max_body_bytes:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if not message.get("more_body", False):
                complete = True
                break
        if complete and size <= self.max_body_bytes:
            problem = body_problem(b"".join(m.get("body", b"") for m in messages))
            if problem is not None:
                await _refuse("body", f"The JSON body is refused: {problem}.")(scope, receive, send)
                return
        replay = iter(messages)

        async def replaying_receive() -> Message:
            for message in replay:
                return message
            return await receive()

        await self.app(scope, replaying_receive, send)
