"""``preflab export``: labels as JSONL, JSON or CSV (the same code as GET /api/v1/labels/export),
or with ``--format minari`` an experiment's labelled clips and labels as a Minari dataset
(``trainer/minari_export.py``; a directory, so the command line's only)."""

from __future__ import annotations

import contextlib
import datetime as dt
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from preflab.commands._common import database, fail

if TYPE_CHECKING:  # for annotations only: the command imports the server's modules when it runs
    from sqlalchemy.orm import Session

    from app.models import Experiment, Labeller


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export(
        format: str = typer.Option("jsonl", "--format", "-f", help="jsonl, json, csv or minari."),
        experiment: str = typer.Option(None, "--experiment", "-e", help="Experiment id or name."),
        labeller: str = typer.Option(None, "--labeller", help="Labeller id or name."),
        since_id: int = typer.Option(None, "--since-id", help="Only labels with a larger id."),
        since: str = typer.Option(
            None, "--since", help="Only labels created/changed at or after (ISO 8601, UTC if no zone)."
        ),
        offset: int = typer.Option(0, "--offset", min=0),
        limit: int = typer.Option(None, "--limit", min=1),
        out: Path = typer.Option(
            None,
            "--out",
            "-o",
            help="Write here instead of stdout (minari: the datasets root; default MINARI_DATASETS_PATH or ~/.minari/datasets).",
        ),
        dataset_id: str = typer.Option(
            None, "--dataset-id", help="minari: the dataset id (default preflab/<experiment>/prefs-v0)."
        ),
        force: bool = typer.Option(False, "--force", help="minari: replace a dataset of that id."),
        skip_missing: bool = typer.Option(
            False, "--skip-missing", help="minari: leave out clips whose segment file is missing, and their labels."
        ),
    ) -> None:
        """Export labels, oldest first; rows carry a schema_version. --format minari writes a Minari dataset."""

        from app.export import FORMATS, ExportFilter, iter_export
        from app.models import Experiment, Labeller

        if format not in (*FORMATS, "minari"):
            fail(f"--format must be one of {', '.join(FORMATS)} or minari, not {format!r}")
        if format != "minari" and (dataset_id or force or skip_missing):
            fail("--dataset-id, --force and --skip-missing are for --format minari")
        if format == "minari" and not experiment:
            fail("--format minari exports one experiment: name it with --experiment (see `preflab experiment list`).")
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
            if format == "minari":
                assert exp_id is not None
                _export_minari(db, exp_id, filt, out, dataset_id, force=force, skip_missing=skip_missing)
                return
            target = open(out, "w", encoding="utf-8", newline="") if out else contextlib.nullcontext(sys.stdout)  # noqa: SIM115
            with target as stream, db.read_session() as s:
                for chunk in iter_export(s, format, filt):  # type: ignore[arg-type]
                    stream.write(chunk)
        if out:
            typer.echo(f"wrote {out}", err=True)


def _export_minari(
    db: Any, exp_id: int, filt: Any, out: Path | None, dataset_id: str | None, *, force: bool, skip_missing: bool
) -> None:
    from app.export import preference_rows
    from app.models import Experiment

    try:  # before reading anything: a missing package is the first thing to say
        from trainer.minari_export import (
            MinariExportError,
            datasets_root,
            default_dataset_id,
            require_minari,
            write_minari_dataset,
        )

        require_minari()
    except ImportError as exc:  # the trainer's own dependencies (numpy, gymnasium, MuJoCo)
        fail(f"The Minari export needs the trainer's packages ({exc}); install preflab with its dependencies.")
    except MinariExportError as exc:
        fail(str(exc))
    with db.read_session() as s:
        exp = s.get(Experiment, exp_id)
        assert exp is not None
        experiment = {"id": exp.id, "name": exp.name, "env_id": exp.env_id}
        labels, clips = preference_rows(s, filt)
    root = datasets_root(out)
    try:
        done = write_minari_dataset(
            experiment=experiment,
            labels=labels,
            clips=clips,
            data_dir=db.settings.data_dir,
            root=root,
            dataset_id=dataset_id or default_dataset_id(experiment["name"], experiment["id"]),
            force=force,
            skip_missing=skip_missing,
        )
    except MinariExportError as exc:
        fail(str(exc))
    typer.echo(
        f"wrote Minari dataset {done.dataset_id} to {done.path}: {done.episodes} episodes ({done.steps} steps), "
        f"{done.labels} labels in data/preferences.jsonl"
    )
    if done.repeated:
        typer.echo(
            f"{done.repeated} episode(s) end on a repeated observation (no MuJoCo state that replays to the recorded observations)"
        )
    if done.rewards_unknown:
        typer.echo(f"{done.rewards_unknown} episode(s) have no true rewards: zeros, rewards_known false")
    if done.skipped_clips:
        typer.echo(
            f"left out {len(done.skipped_clips)} clip(s) without a segment file ({done.skipped_labels} labels): "
            + ", ".join(map(str, done.skipped_clips[:20]))
        )
    hint = f"MINARI_DATASETS_PATH={shlex.quote(str(root))} " if out is not None else ""
    typer.echo(f"load it: {hint}python -c \"import minari; print(minari.load_dataset('{done.dataset_id}'))\"")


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
