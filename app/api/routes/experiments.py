"""Experiments: labellers list the active ones; admins create, read and change them."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.api.deps import AdminUser, Caller, CurrentLabeller, ReadSessionDep, SessionDep
from app.api.schemas import (
    ADMIN_ONLY,
    ExperimentCreate,
    ExperimentDetail,
    ExperimentPublic,
    ExperimentsPublic,
    ExperimentUpdate,
)
from app.contract.settings import experiment_problem
from app.errors import unprocessable
from app.models import Experiment
from app.studies.participants import study_experiment

router = APIRouter(prefix="/experiments", tags=["experiments"])


def get_experiment(session: Session, experiment_id: int, labeller: Caller | None = None) -> Experiment:
    """The experiment, or 404; labellers (not admins) only see active ones."""
    experiment = session.get(Experiment, experiment_id)
    hidden = (
        labeller is not None and labeller.role != "admin" and experiment is not None and experiment.status != "active"
    )
    if experiment is None or hidden:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"No experiment {experiment_id}; list them with GET /api/v1/experiments."
        )
    return experiment


def check_config(env_id: str, config: dict) -> None:
    """422 naming every unknown or out-of-range learning setting (the settings model the
    worker runs from), so a bad config is refused when it is sent, not when a worker
    first starts on it."""
    if problem := experiment_problem(env_id, config):
        raise unprocessable(("body", "config"), problem)


@router.get("")
def list_experiments(labeller: CurrentLabeller, session: ReadSessionDep) -> ExperimentsPublic:
    """Experiments: active ones for labellers, all for admins (newest first)."""
    stmt = select(Experiment).order_by(Experiment.id.desc())
    if labeller.role != "admin":
        stmt = stmt.where(Experiment.status == "active")
        if (own := study_experiment(session, labeller.id)) is not None:
            stmt = stmt.where(Experiment.id == own)  # a study participant sees their study's only
    rows = session.scalars(stmt).all()
    return ExperimentsPublic(data=[ExperimentPublic.model_validate(e) for e in rows], count=len(rows))


@router.post(
    "", status_code=status.HTTP_201_CREATED, responses={**ADMIN_ONLY, 409: {"description": "The name is taken."}}
)
def create_experiment(body: ExperimentCreate, _admin: AdminUser, session: SessionDep) -> ExperimentDetail:
    """Create an experiment (name must be new)."""
    if session.scalar(select(func.count()).where(Experiment.name == body.name)):
        raise HTTPException(status.HTTP_409_CONFLICT, f"An experiment named {body.name!r} exists; pick another name.")
    check_config(body.env_id, body.config)
    experiment = Experiment(name=body.name, env_id=body.env_id, description=body.description, config=body.config)
    session.add(experiment)
    session.flush()
    return ExperimentDetail.model_validate(experiment)


@router.get(
    "/{experiment_id}",
    responses={404: {"description": "No such experiment, or (to labellers) one that is paused or finished."}},
)
def read_experiment(
    experiment_id: int, labeller: CurrentLabeller, session: ReadSessionDep
) -> ExperimentDetail | ExperimentPublic:
    """One experiment (admins also see its config)."""
    experiment = get_experiment(session, experiment_id, labeller)
    if labeller.role != "admin" and study_experiment(session, labeller.id) not in (None, experiment_id):
        # The same 404 as a missing one: a study participant sees their study's experiment only.
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"No experiment {experiment_id}; list them with GET /api/v1/experiments."
        )
    if labeller.role == "admin":
        return ExperimentDetail.model_validate(experiment)
    return ExperimentPublic.model_validate(experiment)


@router.patch("/{experiment_id}", responses={**ADMIN_ONLY, 404: {"description": "No such experiment."}})
def update_experiment(
    experiment_id: int, body: ExperimentUpdate, _admin: AdminUser, session: SessionDep
) -> ExperimentDetail:
    """Change description, status (active/paused/done) or config (replaced whole)."""
    experiment = get_experiment(session, experiment_id)
    if body.config is not None:
        check_config(experiment.env_id, body.config)
    for field in body.model_fields_set:
        value = getattr(body, field)
        if value is None:
            raise unprocessable(("body", field), f"{field} may not be null; leave it out to keep it.")
        setattr(experiment, field, value)
    session.flush()
    return ExperimentDetail.model_validate(experiment)
