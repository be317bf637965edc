"""Clips of an experiment (admin only: they carry true returns that labellers never see)."""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import APIRouter, HTTPException, Query, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.deps import AdminUser, ReadSessionDep, SessionDep
from app.api.routes.experiments import get_experiment
from app.api.schemas import ClipPublic, ClipsCreate, ClipsInserted, ClipsPublic
from app.models import Clip, Round

router = APIRouter(prefix="/experiments", tags=["clips"])

RETRY_MESSAGE = "A concurrent request inserted some of the same rows; send this request again (it is idempotent)."


def round_ids(session: Session, experiment_id: int, indexes: Iterable[int | None]) -> dict[int, int]:
    """Round index -> round id for this experiment, creating the rounds that do not exist yet."""
    wanted = {i for i in indexes if i is not None}
    if not wanted:
        return {}
    found = dict(
        session.execute(
            select(Round.index, Round.id).where(Round.experiment_id == experiment_id, Round.index.in_(wanted))
        ).all()
    )
    for index in sorted(wanted - found.keys()):
        new = Round(experiment_id=experiment_id, index=index)
        session.add(new)
        session.flush()
        found[index] = new.id
    return found


def round_indexes(session: Session, ids: Iterable[int | None]) -> dict[int, int]:
    """Round id -> round index."""
    wanted = {i for i in ids if i is not None}
    if not wanted:
        return {}
    return dict(session.execute(select(Round.id, Round.index).where(Round.id.in_(wanted))).all())


def _out(clip: Clip, indexes: dict[int, int]) -> ClipPublic:
    out = ClipPublic.model_validate(clip)
    out.round_index = indexes.get(clip.round_id) if clip.round_id is not None else None
    return out


@router.post("/{experiment_id}/clips", status_code=status.HTTP_201_CREATED)
def insert_clips(experiment_id: int, body: ClipsCreate, _admin: AdminUser, session: SessionDep) -> ClipsInserted:
    """Insert clips in bulk; a key that exists returns the stored clip unchanged."""
    get_experiment(session, experiment_id)
    keys = list(dict.fromkeys(c.key for c in body.clips))
    existing: dict[str, Clip] = {}
    for start in range(0, len(keys), 1000):
        chunk = keys[start : start + 1000]
        existing.update(
            (c.key, c)
            for c in session.scalars(select(Clip).where(Clip.experiment_id == experiment_id, Clip.key.in_(chunk)))
        )
    rounds = round_ids(session, experiment_id, (c.round_index for c in body.clips if c.key not in existing))
    created = 0
    for item in body.clips:
        if item.key in existing:
            continue
        clip = Clip(
            experiment_id=experiment_id,
            round_id=rounds.get(item.round_index) if item.round_index is not None else None,
            key=item.key,
            video_path=item.video_path,
            segment_path=item.segment_path,
            n_steps=item.n_steps,
            fps=item.fps,
            true_return=item.true_return,
            info=item.info,
        )
        session.add(clip)
        existing[item.key] = clip
        created += 1
    try:
        session.flush()
    except IntegrityError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, RETRY_MESSAGE) from exc
    indexes = round_indexes(session, (c.round_id for c in existing.values()))
    data = [_out(existing[c.key], indexes) for c in body.clips]
    return ClipsInserted(data=data, count=len(data), created=created)


@router.get("/{experiment_id}/clips")
def list_clips(
    experiment_id: int,
    _admin: AdminUser,
    session: ReadSessionDep,
    offset: int = Query(0, ge=0),
    limit: int = Query(100, ge=1, le=10_000),
) -> ClipsPublic:
    """Clips of an experiment by id, with offset/limit paging."""
    get_experiment(session, experiment_id)
    total = session.scalar(select(func.count()).select_from(Clip).where(Clip.experiment_id == experiment_id)) or 0
    rows = session.scalars(
        select(Clip).where(Clip.experiment_id == experiment_id).order_by(Clip.id).offset(offset).limit(limit)
    ).all()
    indexes = round_indexes(session, (c.round_id for c in rows))
    return ClipsPublic(data=[_out(c, indexes) for c in rows], count=total)
