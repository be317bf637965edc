"""Comparisons (pairs to label) of an experiment: what the trainer inserts (admin only)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, status
from sqlalchemy import func, select, tuple_
from sqlalchemy.exc import IntegrityError

from app.api.deps import AdminUser, ReadSessionDep, SessionDep
from app.api.routes.clips import RETRY_MESSAGE, round_ids, round_indexes
from app.api.routes.experiments import get_experiment
from app.api.schemas import ComparisonPublic, ComparisonsCreate, ComparisonsInserted, ComparisonsPublic
from app.errors import unprocessable
from app.models import Clip, Comparison

router = APIRouter(prefix="/experiments", tags=["comparisons"])


def _out(c: Comparison, indexes: dict[int, int]) -> ComparisonPublic:
    out = ComparisonPublic.model_validate(c)
    out.round_index = indexes.get(c.round_id) if c.round_id is not None else None
    return out


@router.post("/{experiment_id}/comparisons", status_code=status.HTTP_201_CREATED)
def insert_comparisons(
    experiment_id: int, body: ComparisonsCreate, _admin: AdminUser, session: SessionDep
) -> ComparisonsInserted:
    """Insert pairs in bulk; a pair that exists (either order) returns the stored one unchanged."""
    get_experiment(session, experiment_id)
    clip_ids = {c.clip_a_id for c in body.comparisons} | {c.clip_b_id for c in body.comparisons}
    known: set[int] = set()
    ids = sorted(clip_ids)
    for start in range(0, len(ids), 1000):
        known.update(
            session.scalars(
                select(Clip.id).where(Clip.experiment_id == experiment_id, Clip.id.in_(ids[start : start + 1000]))
            )
        )
    missing = sorted(clip_ids - known)
    if missing:
        shown = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
        raise unprocessable(
            ("body", "comparisons"),
            f"clip ids not in experiment {experiment_id}: {shown}; insert the clips first (POST .../clips)",
        )

    # A pair is unordered: (a, b) and (b, a) are the same comparison.
    def key(a: int, b: int) -> tuple[int, int]:
        return (a, b) if a < b else (b, a)

    keys = list(dict.fromkeys(key(c.clip_a_id, c.clip_b_id) for c in body.comparisons))
    existing: dict[tuple[int, int], Comparison] = {}
    for start in range(0, len(keys), 500):
        chunk = keys[start : start + 500]
        both = chunk + [(b, a) for a, b in chunk]
        for c in session.scalars(
            select(Comparison).where(
                Comparison.experiment_id == experiment_id, tuple_(Comparison.clip_a_id, Comparison.clip_b_id).in_(both)
            )
        ):
            existing[key(c.clip_a_id, c.clip_b_id)] = c
    rounds = round_ids(session, experiment_id, (c.round_index for c in body.comparisons))
    created = 0
    for item in body.comparisons:
        k = key(item.clip_a_id, item.clip_b_id)
        if k in existing:
            continue
        comparison = Comparison(
            experiment_id=experiment_id,
            clip_a_id=item.clip_a_id,
            clip_b_id=item.clip_b_id,
            round_id=rounds.get(item.round_index) if item.round_index is not None else None,
            priority=item.priority,
            labels_wanted=item.labels_wanted,
            labels_done=0,
            needs_labels=True,
            is_gold=item.is_gold,
        )
        session.add(comparison)
        existing[k] = comparison
        created += 1
    try:
        session.flush()
    except IntegrityError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, RETRY_MESSAGE) from exc
    indexes = round_indexes(session, (c.round_id for c in existing.values()))
    data = [_out(existing[key(c.clip_a_id, c.clip_b_id)], indexes) for c in body.comparisons]
    return ComparisonsInserted(data=data, count=len(data), created=created)


@router.get("/{experiment_id}/comparisons")
def list_comparisons(
    experiment_id: int,
    _admin: AdminUser,
    session: ReadSessionDep,
    open_only: bool = Query(False, description="Only pairs that still want labels."),
    offset: int = Query(0, ge=0),
    limit: int = Query(100, ge=1, le=10_000),
) -> ComparisonsPublic:
    """Comparisons of an experiment by id, with offset/limit paging."""
    get_experiment(session, experiment_id)
    where = [Comparison.experiment_id == experiment_id]
    if open_only:
        where.append(Comparison.needs_labels == True)  # noqa: E712
    total = session.scalar(select(func.count()).select_from(Comparison).where(*where)) or 0
    rows = session.scalars(select(Comparison).where(*where).order_by(Comparison.id).offset(offset).limit(limit)).all()
    indexes = round_indexes(session, (c.round_id for c in rows))
    return ComparisonsPublic(data=[_out(c, indexes) for c in rows], count=total)
