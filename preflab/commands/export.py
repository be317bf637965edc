"""``preflab export``: labels as JSONL, JSON or CSV (the same code as GET /api/v1/labels/export)."""

from __future__ import annotations

import contextlib
import datetime as dt
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from preflab.commands._common import database, fail

if TYPE_CHECKING:  # for annotations only: the command imports the server's modules when it runs
    from sqlalchemy.orm import Session

    from app.models import Experiment, Labeller


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export(
        format: str = typer.Option("jsonl", "--format", "-f", help="jsonl, json or csv."),
        experiment: str = typer.Option(None, "--experiment", "-e", help="Experiment id or name."),
        labeller: str = typer.Option(None, "--labeller", help="Labeller id or name."),
        since_id: int = typer.Option(None, "--since-id", help="Only labels with a larger id."),
        since: str = typer.Option(
            None, "--since", help="Only labels created/changed at or after (ISO 8601, UTC if no zone)."
        ),
        offset: int = typer.Option(0, "--offset", min=0),
        limit: int = typer.Option(None, "--limit", min=1),
        out: Path = typer.Option(None, "--out", "-o", help="Write here instead of stdout."),
    ) -> None:
        """Export labels, oldest first; rows carry a schema_version."""

        from app.export import FORMATS, ExportFilter, iter_export
        from app.models import Experiment, Labeller

        if format not in FORMATS:
            fail(f"--format must be one of {', '.join(FORMATS)}, not {format!r}")
        when = None
        if since:
            try:
                when = dt.datetime.fromisoformat(since.replace("Z", "+00:00"))
            except ValueError:
                fail(f"--since {since!r} is not an ISO 8601 time, e.g. 2026-12-13T10:00:00Z")
            if when.tzinfo is None:
                when = when.replace(tzinfo=dt.UTC)
        with database() as db:
            with db.read_session() as s:
                exp_id = _resolve(s, Experiment, experiment, "experiment", "preflab experiment list")
                lab_id = _resolve(s, Labeller, labeller, "labeller", "preflab labeller list")
            filt = ExportFilter(
                experiment_id=exp_id, labeller_id=lab_id, since_id=since_id, since=when, offset=offset, limit=limit
            )
            target = open(out, "w", encoding="utf-8", newline="") if out else contextlib.nullcontext(sys.stdout)  # noqa: SIM115
            with target as stream, db.read_session() as s:
                for chunk in iter_export(s, format, filt):  # type: ignore[arg-type]
                    stream.write(chunk)
        if out:
            typer.echo(f"wrote {out}", err=True)


def _resolve(
    session: Session, model: type[Experiment] | type[Labeller], value: str | None, what: str, hint: str
) -> int | None:
    from sqlalchemy import select

    if value is None:
        return None
    row = session.scalar(select(model.id).where(model.name == value))
    if row is None and value.isdigit():
        row = session.scalar(select(model.id).where(model.id == int(value)))
    if row is None:
        fail(f"No {what} named or numbered {value!r}; see `{hint}`.")
    return row
