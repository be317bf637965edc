"""Labels: answer an assignment, change or undo your answer, list your recent answers.

The rules live in app/labelling.py; this module maps them to HTTP. A refused operation
(``LabelError``) becomes its status with ``{"detail", "code"}`` (app/errors.py).
"""

from __future__ import annotations

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from app.api.deps import CurrentLabeller, DatabaseDep, ReadSessionDep, SettingsDep
from app.api.routes.queue import assignment_views
from app.api.schemas import LabelCreate, LabelPublic, LabelRefused, LabelsPublic, LabelUpdate, UndoPublic
from app.labelling import change_label, submit_label, undo_label
from app.models import Label

router = APIRouter(prefix="/labels", tags=["labels"])

_CLOSED = (
    "The experiment is paused (code `experiment_paused`) or finished (`experiment_done`): nothing stored or changed."
)
_YOURS = {"model": LabelRefused, "description": "You have no such label."}


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={200: {"description": "The same answer was already stored (idempotent repeat)."},
               404: {"model": LabelRefused, "description": "No such assignment of yours."},
               409: {"model": LabelRefused, "description": "You answered this pair differently (use PUT); or " + _CLOSED},
               410: {"model": LabelRefused, "description": "The lease expired and the pair went to others."}},
)  # fmt: skip
async def create_label(
    body: LabelCreate, labeller: CurrentLabeller, db: DatabaseDep, response: Response
) -> LabelPublic:
    """Answer an assignment; repeating the same answer is a no-op (200)."""

    def work() -> tuple[LabelPublic, bool]:
        with db.session() as session:
            label, created = submit_label(
                session,
                labeller.id,
                body.assignment_id,
                body.choice,
                body.response_ms,
                strength=body.strength,
                answered_at=body.answered_at,
            )
            return LabelPublic.model_validate(label), created

    # Async route, database work in the pool: one thread hop (see routes/queue.py).
    out, created = await run_in_threadpool(work)
    if not created:
        response.status_code = status.HTTP_200_OK
    return out


@router.get("/mine")
def my_labels(
    labeller: CurrentLabeller,
    session: ReadSessionDep,
    experiment_id: int | None = None,
    limit: int = Query(50, ge=1, le=1000),
) -> LabelsPublic:
    """Your most recent labels, newest first."""
    stmt = (
        select(Label)
        .where(Label.labeller_id == labeller.id)
        .order_by(Label.created_at.desc(), Label.id.desc())
        .limit(limit)
    )
    if experiment_id is not None:
        stmt = stmt.where(Label.experiment_id == experiment_id)
    rows = session.scalars(stmt).all()
    return LabelsPublic(data=[LabelPublic.model_validate(r) for r in rows], count=len(rows))


@router.put(
    "/{label_id}",
    responses={
        404: _YOURS,
        409: {"model": LabelRefused, "description": "A skip whose pair is full since; or " + _CLOSED},
    },
)
def update_label(label_id: int, body: LabelUpdate, labeller: CurrentLabeller, db: DatabaseDep) -> LabelPublic:
    """Change your answer to a pair (same label id and sides)."""
    with db.session() as session:
        label = change_label(session, labeller.id, label_id, body.choice, body.response_ms, strength=body.strength)
        return LabelPublic.model_validate(label)


@router.delete(
    "/{label_id}",
    responses={
        404: _YOURS,
        409: {"model": LabelRefused, "description": "A skip whose pair is full since; or " + _CLOSED},
    },
)
def delete_label(label_id: int, labeller: CurrentLabeller, db: DatabaseDep, settings: SettingsDep) -> UndoPublic:
    """Undo your answer: the pair comes back to you first, same sides."""
    with db.session() as session:
        assignment = undo_label(session, labeller.id, label_id, lease_seconds=settings.lease_seconds)
        view = assignment_views(session, [assignment])[0]
    return UndoPublic(undone=label_id, assignment=view)
