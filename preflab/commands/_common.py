"""Small helpers shared by the operator commands (database access with clear errors,
KEY=VALUE options)."""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import typer


@contextmanager
def database() -> Iterator[Any]:
    """The configured Database; a missing schema or server becomes a message, not a traceback."""
    from sqlalchemy.exc import OperationalError, ProgrammingError

    from app.db import Database

    db = Database()
    try:
        yield db
    except (OperationalError, ProgrammingError) as exc:
        text = str(exc.orig) if getattr(exc, "orig", None) else str(exc)
        typer.secho(f"Database error: {text.splitlines()[0]}", fg="red", err=True)
        if "no such table" in text or "does not exist" in text:
            typer.echo("The schema is missing: run `preflab db upgrade` first.", err=True)
        else:
            typer.echo("Check PREFLAB_DATABASE_URL and that the database server is running.", err=True)
        raise typer.Exit(1) from exc
    finally:
        db.dispose()


def fail(message: str, code: int = 1) -> None:
    typer.secho(message, fg="red", err=True)
    raise typer.Exit(code)


def exit_if_disk_full(exc: BaseException, directory: object, again: str) -> None:
    """A full disk (ENOSPC/EDQUOT anywhere in ``exc``'s chain) becomes a message saying
    what to do and exit 1; anything else returns so the caller can re-raise it."""
    import errno

    full = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in full:
            where = cur.filename or directory
            fail(
                f"The disk is full (no space left writing {where}). Nothing complete was lost: "
                f"checkpoints are written to a temporary name and renamed. Free space on the disk "
                f"holding {directory}, then {again}."
            )
        cur = cur.__cause__ or cur.__context__


def json_value(key: str, raw: str) -> Any:
    """VALUE read as JSON (numbers, lists, objects, true/null), else the text as it is."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def number(key: str, raw: str) -> float:
    """VALUE as a float; ValueError saying it is not a number otherwise."""
    try:
        return float(raw)
    except ValueError:
        raise ValueError(f"{raw!r} is not a number") from None


def parse_key_values(
    items: Iterable[str],
    option: str,
    *,
    example: str = "",
    keys: Collection[str] | None = None,
    value: Callable[[str, str], Any] = json_value,
    dashes: bool = False,
    empty_key: bool = False,
) -> dict[str, Any]:
    """Repeated ``KEY=VALUE`` options (``--param``, ``--teacher-param``, ``--set``) as a dict.

    KEY is stripped (with ``dashes``, its '-' read as '_', so a field can be spelt like an
    option); VALUE is everything after the first '=', turned into the value by
    ``value(key, raw)``; a later item overrides an earlier one. Bad input is a
    ``typer.BadParameter`` on ``option`` that says what was wrong: without ``keys``, an item
    with no '=' (or an empty KEY, unless ``empty_key`` lets the caller judge it) is told it is
    not KEY=VALUE, with ``example``; with ``keys``, such an item and an unknown KEY are told
    the keys there are. A ``ValueError`` from ``value`` is the message for a bad VALUE.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if dashes:
            key = key.replace("-", "_")
        if keys is not None:
            if not sep or key not in keys:
                known = ", ".join(sorted(keys))
                raise typer.BadParameter(f"{item!r}: expected KEY=VALUE with KEY one of {known}", param_hint=option)
        elif not sep or not (key or empty_key):
            raise typer.BadParameter(f"{item!r} is not KEY=VALUE (e.g. {example})", param_hint=option)
        try:
            out[key] = value(key, raw)
        except ValueError as exc:
            raise typer.BadParameter(f"{item!r}: {exc}", param_hint=option) from None
    return out
