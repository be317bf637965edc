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
