"""Small helpers shared by the operator commands (database access with clear errors)."""

from __future__ import annotations

from collections.abc import Iterator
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
