"""Labels: answer an assignment, change or undo your answer, list your recent answers.

The rules live in app/labelling.py; this module maps them to HTTP.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, Response, status
from starlette.concurrency import run_in_threadpool
from sqlalchemy import select

from app.api.deps import CurrentLabeller, DatabaseDep, ReadSessionDep, SettingsDep
from app.api.routes.queue import assignment_views
from app.api.schemas import LabelCreate, LabelPublic, LabelsPublic, LabelUpdate, UndoPublic
from app.labelling import LabelError, change_label, submit_label, undo_label
from app.models import Label

router = APIRouter(prefix="/labels", tags=["labels"])


def _http(error: LabelError) -> HTTPException:
    return HTTPException(error.status_code, error.message)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={200: {"description": "The same answer was already stored (idempotent repeat)."},
               404: {"description": "No such assignment of yours."},
               409: {"description": "You answered this pair differently; use PUT."},
               410: {"description": "The lease expired and the pair went to others."}},
)
async def create_label(body: LabelCreate, labeller: CurrentLabeller, db: DatabaseDep, response: Response) -> LabelPublic:
    """Answer an assignment; repeating the same answer is a no-op (200)."""

    def work() -> tuple[LabelPublic, bool]:
        with db.session() as session:
            label, created = submit_label(session, labeller.id, body.assignment_id, body.choice, body.response_ms)
            return LabelPublic.model_validate(label), created

    try:
        # Async route, database work in the pool: one thread hop (see routes/queue.py).
        out, created = await run_in_threadpool(work)
    except LabelError as exc:
        raise _http(exc) from exc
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
    stmt = select(Label).where(Label.labeller_id == labeller.id).order_by(Label.created_at.desc(), Label.id.desc()).limit(limit)
    if experiment_id is not None:
        stmt = stmt.where(Label.experiment_id == experiment_id)
    rows = session.scalars(stmt).all()
    return LabelsPublic(data=[LabelPublic.model_validate(r) for r in rows], count=len(rows))


@router.put("/{label_id}")
def update_label(label_id: int, body: LabelUpdate, labeller: CurrentLabeller, db: DatabaseDep) -> LabelPublic:
    """Change your answer to a pair (same label id and sides)."""
    try:
        with db.session() as session:
            label = change_label(session, labeller.id, label_id, body.choice, body.response_ms)
            return LabelPublic.model_validate(label)
    except LabelError as exc:
        raise _http(exc) from exc


@router.delete("/{label_id}")
def delete_label(label_id: int, labeller: CurrentLabeller, db: DatabaseDep, settings: SettingsDep) -> UndoPublic:
    """Undo your answer: the pair comes back to you first, same sides."""
    try:
        with db.session() as session:
            assignment = undo_label(session, labeller.id, label_id, lease_seconds=settings.lease_seconds)
            view = assignment_views(session, [assignment])[0]
    except LabelError as exc:
        raise _http(exc) from exc
    return UndoPublic(undone=label_id, assignment=view)
