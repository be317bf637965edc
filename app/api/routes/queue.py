"""What a labeller labels next: their queue, the next pair, their progress."""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Any
from urllib.parse import quote

from fastapi import APIRouter, Query
from sqlalchemy import Connection, Select, bindparam, func, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.deps import Caller, CurrentLabeller, DatabaseDep, SettingsDep
from app.api.routes.experiments import get_experiment
from app.api.schemas import AssignmentPublic, ClipView, NextPublic, Progress, QueuePublic
from app.assignment import EXPERIMENT, LABELLER, MAX_QUEUE, Lease, next_assignments, queue_remaining
from app.labelling import COUNTED_CHOICES
from app.models import Assignment, Clip, Label, UTCDateTime, utcnow
from app.studies.quota import quota_left

router = APIRouter(prefix="/experiments", tags=["labelling"])


def media_url(video_path: str) -> str:
    return "/media/" + quote(video_path)


_CLIPS = select(Clip.id, Clip.video_path, Clip.n_steps, Clip.fps).where(Clip.id.in_(bindparam("ids", expanding=True)))


def assignment_views(session: Session, assignments: Sequence[Lease | Assignment]) -> list[AssignmentPublic]:
    """Assignments as the page needs them, with both clips (one query for all clips)."""
    if not assignments:
        return []
    ids = {a.left_clip_id for a in assignments} | {a.right_clip_id for a in assignments}
    clips = {row.id: row for row in session.execute(_CLIPS, {"ids": sorted(ids)})}

    def view(clip_id: int) -> ClipView:
        c = clips[clip_id]
        return ClipView(
            clip_id=c.id,
            url=media_url(c.video_path),
            n_steps=c.n_steps,
            fps=c.fps,
            duration_s=round(c.n_steps / c.fps, 3),
        )

    return [
        AssignmentPublic(
            assignment_id=a.id,
            comparison_id=a.comparison_id,
            experiment_id=a.experiment_id,
            expires_at=a.expires_at,
            left=view(a.left_clip_id),
            right=view(a.right_clip_id),
        )
        for a in assignments
    ]


@cache
def _progress_stmt() -> Select[int, int, int]:
    mine = (
        select(func.count())
        .select_from(Label)
        .where(
            Label.labeller_id == LABELLER, Label.experiment_id == EXPERIMENT, Label.choice.in_(sorted(COUNTED_CHOICES))
        )
    )
    today = mine.where(Label.created_at >= bindparam("midnight", type_=UTCDateTime()))
    return select(today.scalar_subquery(), mine.scalar_subquery(), queue_remaining())


def progress_of(
    session: Session | Connection, labeller_id: int, experiment_id: int, *, active: bool = True
) -> Progress:
    """Today's and all-time answers (skips not counted) and what is left, in one query
    (and, for a study participant, one more: what their quota still needs)."""
    now = utcnow()
    midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
    params = {"labeller_id": labeller_id, "experiment_id": experiment_id, "now": now, "midnight": midnight}
    today, total, remaining = session.execute(_progress_stmt(), params).one()
    return Progress(
        labelled_today=today,
        labelled_total=total,
        queue_remaining=max(0, remaining) if active else 0,
        quota_remaining=quota_left(session, labeller_id, experiment_id),
    )


def _queue(
    db: DatabaseDep, labeller: Caller, experiment_id: int, n: int, lease_seconds: int
) -> tuple[list[AssignmentPublic], Progress]:
    # The claim runs in a short write transaction; progress is read afterwards without
    # the write lock, so on SQLite other labellers wait only for the claim itself.
    # A paused or finished experiment is a 404 to labellers (as on every route; the page
    # polls until it is active again) and an empty queue to admins.
    with db.session() as session:
        experiment = get_experiment(session, experiment_id, labeller)
        active = experiment.status == "active"
        items = next_assignments(session, labeller.id, experiment, n, lease_seconds=lease_seconds)
        views = assignment_views(session, items)
    # A plain connection, not a session: one SELECT needs no ORM unit of work.
    with db.read_engine.connect() as conn:
        progress = progress_of(conn, labeller.id, experiment_id, active=active)
    return views, progress


_HIDDEN: dict[int | str, dict[str, Any]] = {
    404: {"description": "No such experiment, or (to labellers) one that is paused or finished."}
}


# The labelling routes are async and hand their database work to the thread pool
# themselves: one thread hop per request (a sync route costs a second one, for
# validating the response in the pool).
@router.get("/{experiment_id}/queue", responses=_HIDDEN)
async def read_queue(
    experiment_id: int,
    labeller: CurrentLabeller,
    db: DatabaseDep,
    settings: SettingsDep,
    n: int = Query(2, ge=1, le=MAX_QUEUE, description="How many pairs: the first to show, the rest to prefetch."),
) -> QueuePublic:
    """Up to n open pairs for you (your open ones first); empty when nothing is left."""
    views, progress = await run_in_threadpool(_queue, db, labeller, experiment_id, n, settings.lease_seconds)
    return QueuePublic(assignments=views, progress=progress)


@router.get("/{experiment_id}/next", responses=_HIDDEN)
async def read_next(
    experiment_id: int, labeller: CurrentLabeller, db: DatabaseDep, settings: SettingsDep
) -> NextPublic:
    """The pair to label now (null when nothing is left), with your progress."""
    views, progress = await run_in_threadpool(_queue, db, labeller, experiment_id, 1, settings.lease_seconds)
    return NextPublic(assignment=views[0] if views else None, progress=progress)


@router.get("/{experiment_id}/progress", responses=_HIDDEN)
async def read_progress(experiment_id: int, labeller: CurrentLabeller, db: DatabaseDep) -> Progress:
    """Your answers today and in total, and how many pairs are left for you."""

    def work() -> Progress:
        with db.read_session() as session:
            experiment = get_experiment(session, experiment_id, labeller)
            return progress_of(session, labeller.id, experiment_id, active=experiment.status == "active")

    return await run_in_threadpool(work)


__all__ = ["assignment_views", "media_url", "progress_of", "router"]
