"""``preflab study``: study links to post on a study platform (Prolific, MTurk-style):
create one for an experiment, list, show, close or reopen it, list its participants."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from preflab.commands._common import api_fields, database, fail, server_url

if TYPE_CHECKING:  # for annotations only: the commands import the server's modules when they run
    from sqlalchemy.orm import Session

    from app.models import Study

study_app = typer.Typer(help="Study links for study platforms (Prolific, MTurk-style).", no_args_is_help=True)

OPTIONS = {
    "instructions": "--instructions/--instructions-file",
    "consent": "--consent/--consent-file",
    "quota": "--quota",
    "completion_code": "--code",
    "completion_url": "--redirect",
    "participant_param": "--participant-param",
    "study_param": "--study-param",
    "session_param": "--session-param",
}


def register(app: typer.Typer) -> None:
    app.add_typer(study_app, name="study")


def _text(value: str | None, path: Path | None, option: str) -> str:
    if value is not None and path is not None:
        fail(f"Give {option} or {option}-file, not both.", code=2)
    if path is None:
        return value or ""
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        fail(f"{option}-file {path}: cannot read it ({exc}).", code=2)


def _param(name: str) -> str | None:
    return None if name.strip().lower() in ("", "none") else name


def _get(session: Session, who: str) -> Study:
    from sqlalchemy import select

    from app.models import Study

    study = session.get(Study, int(who)) if who.isdigit() else None
    if study is None:
        study = session.scalar(select(Study).where(Study.slug == who))
    if study is None:
        fail(f"No study {who!r} (give its id or slug); see `preflab study list`.")
    return study


def _describe(session: Session, study: Study, base_url: str | None) -> list[str]:
    from app.studies import admin

    c = admin.counts(session, [study.id]).get(study.id, admin.Counts())
    params = [p for p in (study.participant_param, study.study_param, study.session_param) if p]
    completion = []
    if study.completion_code:
        completion.append(f"code {study.completion_code}")
    if study.completion_url:
        completion.append(f"redirect to {study.completion_url}")
    return [
        f"study {study.id} (experiment {study.experiment_id}): {study.status}, quota {study.quota} usable labels",
        f"  link:         {server_url(base_url)}{admin.link_path(study)}",
        f"  reads:        {', '.join(params)} (the participant id is {study.participant_param})",
        f"  completion:   {'; '.join(completion)}",
        f"  participants: {c.participants} (consented {c.consented}, completed {c.completed})",
    ]


@study_app.command("create")
def create(
    experiment: str = typer.Option(..., "--experiment", "-e", help="Experiment name or id."),
    quota: int = typer.Option(..., "--quota", help="Usable labels (left, right, equal) each participant gives."),
    code: str = typer.Option(None, "--code", help="Completion code shown to a participant who is done."),
    redirect: str = typer.Option(
        None, "--redirect", help="Completion URL a participant who is done is sent to ({code}: the code)."
    ),
    instructions: str = typer.Option(None, "--instructions", help="What participants are asked to do."),
    instructions_file: Path = typer.Option(None, "--instructions-file", help="The instructions, from a file."),
    consent: str = typer.Option(None, "--consent", help="The consent text participants agree to."),
    consent_file: Path = typer.Option(None, "--consent-file", help="The consent text, from a file."),
    participant_param: str = typer.Option("PROLIFIC_PID", help="The link's query parameter with the participant id."),
    study_param: str = typer.Option("STUDY_ID", help="The platform's study id parameter ('none': do not read one)."),
    session_param: str = typer.Option(
        "SESSION_ID", help="The platform's session id parameter ('none': do not read one)."
    ),
    base_url: str = typer.Option(None, help="Server address for the link (default http://PREFLAB_HOST:PREFLAB_PORT)."),
) -> None:
    """Create a study link for an experiment and print it (what ``POST
    /api/v1/experiments/{id}/studies`` refuses is refused here too: ``StudyCreate``)."""
    from app.api.schemas import StudyCreate
    from app.studies import admin
    from preflab.commands.worker import find_experiment

    fields: dict[str, Any] = {
        "instructions": _text(instructions, instructions_file, "--instructions"),
        "consent": _text(consent, consent_file, "--consent"),
        "quota": quota,
        "completion_code": code,
        "completion_url": redirect,
        "participant_param": participant_param,
        "study_param": _param(study_param),
        "session_param": _param(session_param),
    }
    body = api_fields(StudyCreate, OPTIONS, **fields)
    with database() as db, db.session() as s:
        exp = find_experiment(s, experiment)
        study = admin.create_study(s, exp.id, body.model_dump())
        lines = _describe(s, study, base_url)
        params = [p for p in (study.participant_param, study.study_param, study.session_param) if p]
    for line in lines:
        typer.echo(line)
    typer.echo(
        "Post the link on the platform with its ids filled in, e.g. on Prolific "
        + "?"
        + "&".join(f"{p}={{{{%{p}%}}}}" for p in params)
        + " (Prolific's 'URL parameters' option adds them)."
    )


@study_app.command("list")
def list_(
    experiment: str = typer.Option(None, "--experiment", "-e", help="Only this experiment's (name or id)."),
    base_url: str = typer.Option(None, help="Server address for the links."),
) -> None:
    """List studies, newest first, with their links and participant counts."""
    from sqlalchemy import select

    from app.models import Study
    from preflab.commands.worker import find_experiment

    with database() as db, db.read_session() as s:
        stmt = select(Study).order_by(Study.id.desc())
        if experiment is not None:
            stmt = stmt.where(Study.experiment_id == find_experiment(s, experiment).id)
        rows = s.scalars(stmt).all()
        for study in rows:
            for line in _describe(s, study, base_url):
                typer.echo(line)
        if not rows:
            typer.echo("No studies yet: `preflab study create --experiment NAME --quota N --code CODE`.")


@study_app.command("show")
def show(
    who: str = typer.Argument(..., help="Study id or slug."),
    base_url: str = typer.Option(None, help="Server address for the link."),
) -> None:
    """One study: its link, what it reads, its completion and its counts."""
    with database() as db, db.read_session() as s:
        for line in _describe(s, _get(s, who), base_url):
            typer.echo(line)


def _set_status(who: str, status: str) -> None:
    from app.studies import admin

    with database() as db, db.session() as s:
        study = _get(s, who)
        admin.set_status(study, status)
        study_id = study.id
    if status == "closed":
        typer.echo(f"study {study_id} is closed: no new participants, no more pairs (done ones still see their code).")
    else:
        typer.echo(f"study {study_id} is open again.")


@study_app.command("close")
def close(who: str = typer.Argument(..., help="Study id or slug.")) -> None:
    """Close a study: the link takes no new participants and gives no more pairs."""
    _set_status(who, "closed")


@study_app.command("open")
def open_(who: str = typer.Argument(..., help="Study id or slug.")) -> None:
    """Reopen a closed study."""
    _set_status(who, "open")


@study_app.command("participants")
def participants(who: str = typer.Argument(..., help="Study id or slug.")) -> None:
    """Who came through the link: platform id, usable labels, consent and completion times."""
    from app.studies import admin

    def when(moment: Any) -> str:
        return "-" if moment is None else f"{moment:%Y-%m-%d %H:%M:%S}"

    with database() as db, db.read_session() as s:
        study = _get(s, who)
        rows = admin.participants(s, study)
    for r in rows:
        typer.echo(
            f"{r['external_id']:<26} labels={r['usable_labels']:<5} consented={when(r['consented_at']):<19}  "
            f"completed={when(r['completed_at'])}"
        )
    if not rows:
        typer.echo("No participants yet.")
