"""Study links (admin only): create one for an experiment, list, read, change or close it,
and see who came through it. The participant side is app/studies/pages.py."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.api.deps import AdminUser, ReadSessionDep, SessionDep
from app.api.routes.experiments import get_experiment
from app.api.schemas import (
    ParticipantPublic,
    ParticipantsPublic,
    StudiesPublic,
    StudyCreate,
    StudyPublic,
    StudyUpdate,
    check_completion,
)
from app.errors import unprocessable
from app.models import Study
from app.studies import admin

router = APIRouter(tags=["studies"])

# Fields a PATCH may set to null: a study may drop its code (keeping a URL) or its URL.
_NULLABLE = frozenset({"completion_code", "completion_url"})


def _get(session: Session, study_id: int) -> Study:
    study = session.get(Study, study_id)
    if study is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"No study {study_id}; list them with GET /api/v1/experiments/<id>/studies."
        )
    return study


def _public(session: Session, study: Study) -> StudyPublic:
    c = admin.counts(session, [study.id]).get(study.id, admin.Counts())
    return StudyPublic.model_validate(admin.view(study, c))


@router.post("/experiments/{experiment_id}/studies", status_code=status.HTTP_201_CREATED)
def create_study(experiment_id: int, body: StudyCreate, _admin: AdminUser, session: SessionDep) -> StudyPublic:
    """Create a study link (/s/<slug>) for an experiment; it is open at once."""
    get_experiment(session, experiment_id)
    study = admin.create_study(session, experiment_id, body.model_dump())
    return _public(session, study)


@router.get("/experiments/{experiment_id}/studies")
def list_studies(experiment_id: int, _admin: AdminUser, session: ReadSessionDep) -> StudiesPublic:
    """The experiment's studies, newest first, with their participant counts."""
    get_experiment(session, experiment_id)
    rows = session.scalars(select(Study).where(Study.experiment_id == experiment_id).order_by(Study.id.desc())).all()
    c = admin.counts(session, [s.id for s in rows])
    data = [StudyPublic.model_validate(admin.view(s, c.get(s.id, admin.Counts()))) for s in rows]
    return StudiesPublic(data=data, count=len(data))


@router.get("/studies/{study_id}", responses={404: {"description": "No such study."}})
def read_study(study_id: int, _admin: AdminUser, session: ReadSessionDep) -> StudyPublic:
    """One study, with its participant counts."""
    return _public(session, _get(session, study_id))


@router.patch("/studies/{study_id}", responses={404: {"description": "No such study."}})
def update_study(study_id: int, body: StudyUpdate, _admin: AdminUser, session: SessionDep) -> StudyPublic:
    """Close (status: closed) or reopen a study, or change its texts, quota or completion."""
    study = _get(session, study_id)
    for field in body.model_fields_set:
        value = getattr(body, field)
        if value is None and field not in _NULLABLE:
            raise unprocessable(("body", field), f"{field} may not be null; leave it out to keep it.")
        if field == "status":
            admin.set_status(study, value)
        else:
            setattr(study, field, value)
    try:
        check_completion(study.completion_code, study.completion_url)
    except ValueError as exc:
        raise unprocessable(("body",), str(exc)) from None
    session.flush()
    return _public(session, study)


@router.get("/studies/{study_id}/participants", responses={404: {"description": "No such study."}})
def list_participants(study_id: int, _admin: AdminUser, session: ReadSessionDep) -> ParticipantsPublic:
    """Who came through the link: platform ids, their labeller, consent and completion times."""
    rows = admin.participants(session, _get(session, study_id))
    return ParticipantsPublic(data=[ParticipantPublic.model_validate(r) for r in rows], count=len(rows))
