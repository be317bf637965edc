"""What operators do with studies, shared by the admin API and ``preflab study``."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from app.models import Participant, Study, utcnow
from app.studies.quota import usable_labels


def new_slug() -> str:
    """22 random URL-safe characters (128 bits): the link cannot be guessed or enumerated.
    Never one starting with ``-``, which a command line would read as an option
    (``preflab study show SLUG``)."""
    while (slug := secrets.token_urlsafe(16)).startswith("-"):
        pass
    return slug


def link_path(study: Study) -> str:
    return f"/s/{study.slug}"


def create_study(session: Session, experiment_id: int, fields: dict[str, Any]) -> Study:
    """A new open study with a fresh slug; ``fields`` as ``app.api.schemas.StudyCreate`` checked them."""
    study = Study(experiment_id=experiment_id, slug=new_slug(), **fields)
    session.add(study)
    session.flush()
    return study


def set_status(study: Study, status: str) -> None:
    """Open or close; closing records when (reopening clears it)."""
    if status != study.status:
        study.status = status
        study.closed_at = utcnow() if status == "closed" else None


@dataclass(frozen=True, slots=True)
class Counts:
    participants: int = 0
    consented: int = 0
    completed: int = 0


def counts(session: Session, study_ids: list[int]) -> dict[int, Counts]:
    """Per study: participants, those who consented, those who completed (one query)."""
    if not study_ids:
        return {}
    rows = session.execute(
        select(
            Participant.study_id,
            func.count(),
            func.sum(case((Participant.consented_at.is_not(None), 1), else_=0)),
            func.sum(case((Participant.completed_at.is_not(None), 1), else_=0)),
        )
        .where(Participant.study_id.in_(study_ids))
        .group_by(Participant.study_id)
    ).all()
    return {sid: Counts(int(n), int(c or 0), int(d or 0)) for sid, n, c, d in rows}


def view(study: Study, c: Counts) -> dict[str, Any]:
    """The study as ``app.api.schemas.StudyPublic`` reads it."""
    columns = {col.key: getattr(study, col.key) for col in Study.__table__.columns}
    return {
        **columns,
        "path": link_path(study),
        "participants": c.participants,
        "consented": c.consented,
        "completed": c.completed,
    }


def participants(session: Session, study: Study) -> list[dict[str, Any]]:
    """Every participant of the study with their usable labels, oldest first."""
    rows = session.scalars(select(Participant).where(Participant.study_id == study.id).order_by(Participant.id)).all()
    out = []
    for p in rows:
        columns = {col.key: getattr(p, col.key) for col in Participant.__table__.columns}
        out.append({**columns, "usable_labels": usable_labels(session, p.labeller_id, study.experiment_id)})
    return out
