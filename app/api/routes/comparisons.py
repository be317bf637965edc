"""Comparisons (pairs to label) of an experiment: what the trainer inserts (admin only)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Query, status
from sqlalchemy import func, select, tuple_
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.deps import AdminUser, ReadSessionDep, SessionDep
from app.api.routes.clips import RETRY_MESSAGE, round_ids, round_indexes
from app.api.routes.experiments import get_experiment
from app.api.schemas import (
    ADMIN_ONLY,
    ComparisonCreate,
    ComparisonPublic,
    ComparisonsCreate,
    ComparisonsInserted,
    ComparisonsPublic,
    Gold,
)
from app.errors import unprocessable
from app.gold import EQUAL, GoldError, answer_for, better_clip, mark_gold, unmark_gold
from app.models import Clip, Comparison

router = APIRouter(prefix="/experiments", tags=["comparisons"])


def _out(c: Comparison, indexes: dict[int, int]) -> ComparisonPublic:
    out = ComparisonPublic.model_validate(c)
    out.round_index = indexes.get(c.round_id) if c.round_id is not None else None
    if c.is_gold:
        out.gold = Gold(better_clip_id=better_clip(c), equal=c.gold_answer == EQUAL)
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
            is_gold=item.gold is not None,
            gold_answer=None if item.gold is None else answer_for_new(item),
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
    open_only: bool = Query(False, description="Only pairs that still want labels (gold pairs always do)."),
    gold_only: bool = Query(False, description="Only gold pairs."),
    offset: int = Query(0, ge=0),
    limit: int = Query(100, ge=1, le=10_000),
) -> ComparisonsPublic:
    """Comparisons of an experiment by id, with offset/limit paging."""
    get_experiment(session, experiment_id)
    where = [Comparison.experiment_id == experiment_id]
    if open_only:
        where.append(Comparison.needs_labels == True)  # noqa: E712
    if gold_only:
        where.append(Comparison.is_gold == True)  # noqa: E712
    total = session.scalar(select(func.count()).select_from(Comparison).where(*where)) or 0
    rows = session.scalars(select(Comparison).where(*where).order_by(Comparison.id).offset(offset).limit(limit)).all()
    indexes = round_indexes(session, (c.round_id for c in rows))
    return ComparisonsPublic(data=[_out(c, indexes) for c in rows], count=total)


def answer_for_new(item: ComparisonCreate) -> str:
    """The stored known answer of a new gold pair (its clips are the item's own)."""
    assert item.gold is not None
    pair = Comparison(clip_a_id=item.clip_a_id, clip_b_id=item.clip_b_id)
    return answer_for(pair, item.gold.better_clip_id, item.gold.equal)


def _comparison(session: Session, experiment_id: int, comparison_id: int) -> Comparison:
    get_experiment(session, experiment_id)
    comparison = session.get(Comparison, comparison_id)
    if comparison is None or comparison.experiment_id != experiment_id:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"No comparison {comparison_id} in experiment {experiment_id}; "
            f"list them with GET /api/v1/experiments/{experiment_id}/comparisons.",
        )
    return comparison


_GOLD_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ADMIN_ONLY,
    404: {"description": "No such experiment, or no such comparison in it."},
}


@router.put("/{experiment_id}/comparisons/{comparison_id}/gold", responses=_GOLD_RESPONSES)
def set_gold(
    experiment_id: int, comparison_id: int, body: Gold, _admin: AdminUser, session: SessionDep
) -> ComparisonPublic:
    """Make a pair gold with its known answer (or change the answer); its labels stay."""
    comparison = _comparison(session, experiment_id, comparison_id)
    try:
        mark_gold(session, comparison, body.better_clip_id, body.equal)
    except GoldError as exc:
        raise unprocessable(("body", "better_clip_id"), str(exc)) from None
    return _out(comparison, round_indexes(session, [comparison.round_id]))


@router.delete("/{experiment_id}/comparisons/{comparison_id}/gold", responses=_GOLD_RESPONSES)
def clear_gold(experiment_id: int, comparison_id: int, _admin: AdminUser, session: SessionDep) -> ComparisonPublic:
    """Make a gold pair an ordinary one again (a no-op on an ordinary pair); its labels stay."""
    comparison = _comparison(session, experiment_id, comparison_id)
    if comparison.is_gold:
        unmark_gold(session, comparison)
    return _out(comparison, round_indexes(session, [comparison.round_id]))
