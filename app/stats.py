"""Read-only summaries of an experiment for operators: worker health, counts, metrics, agreement.

One place for these numbers, so the dashboard page, the status API
(``GET /api/v1/experiments/{id}/status``) and ``preflab status`` all say the same thing.
Every function takes an open SQLAlchemy session (use ``Database.read_session()``: on
SQLite it never takes the write lock) and only reads.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from app.contract.choices import USABLE_CHOICES
from app.contract.lease import STALE_AFTER_S
from app.models import Clip, Comparison, Label, Labeller, Metric, Round, WorkerState, utcnow

# Choices that state a preference (those the reward model trains on); agreement ignores
# cant_tell and skip, which say nothing about which clip is better.
PREFERENCE_CHOICES = tuple(sorted(USABLE_CHOICES))


@dataclass(frozen=True)
class WorkerStatus:
    """The trainer worker as last reported in ``worker_state``.

    ``state`` is ``"never"`` (no worker has reported for this experiment), ``"alive"``
    (it holds the experiment's lock and beat within ``STALE_AFTER_S``), ``"stale"`` (it
    holds the lock but has not beaten for longer: hung, killed or cut off from the
    database; check its log) or ``"stopped"`` (it released the lock on a clean exit).
    ``progress`` is the worker's fraction (0..1) of its current phase, if it reports one.
    """

    state: str
    phase: str | None = None
    progress: float | None = None
    heartbeat_at: dt.datetime | None = None
    heartbeat_age_s: float | None = None
    worker_id: str | None = None
    lease_until: dt.datetime | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def stale(self) -> bool:
        return self.state == "stale"


def worker_status(session: Session, experiment_id: int, now: dt.datetime | None = None) -> WorkerStatus:
    row = session.get(WorkerState, experiment_id)
    if row is None:
        return WorkerStatus(state="never")
    now = now or utcnow()
    age = (now - row.heartbeat_at).total_seconds() if row.heartbeat_at else None
    if age is None:
        state = "never"
    elif row.worker_id is None:  # the worker released its lock: a clean stop, not a failure
        state = "stopped"
    else:
        state = "stale" if age > STALE_AFTER_S else "alive"
    return WorkerStatus(
        state=state,
        phase=row.phase,
        progress=row.progress,
        heartbeat_at=row.heartbeat_at,
        heartbeat_age_s=None if age is None else round(max(age, 0.0), 1),
        worker_id=row.worker_id,
        lease_until=row.lease_until,
        info=dict(row.info or {}),
    )


@dataclass(frozen=True)
class Counts:
    clips: int
    comparisons: int
    labels: int
    open_pairs: int  # ordinary comparisons that still want labels
    labellers: int  # distinct labellers who labelled this experiment
    gold_pairs: int = 0  # gold comparisons (app/gold.py): open to every labeller, never counted as open


def counts(session: Session, experiment_id: int) -> Counts:
    def scalar(stmt: Any) -> int:
        return int(session.scalar(stmt) or 0)

    return Counts(
        clips=scalar(select(func.count()).select_from(Clip).where(Clip.experiment_id == experiment_id)),
        comparisons=scalar(
            select(func.count()).select_from(Comparison).where(Comparison.experiment_id == experiment_id)
        ),
        labels=scalar(select(func.count()).select_from(Label).where(Label.experiment_id == experiment_id)),
        open_pairs=scalar(
            select(func.count())
            .select_from(Comparison)
            .where(
                Comparison.experiment_id == experiment_id,
                Comparison.needs_labels.is_(True),
                Comparison.is_gold.is_(False),
            )
        ),
        labellers=scalar(
            select(func.count(func.distinct(Label.labeller_id))).where(Label.experiment_id == experiment_id)
        ),
        gold_pairs=scalar(
            select(func.count())
            .select_from(Comparison)
            .where(Comparison.experiment_id == experiment_id, Comparison.is_gold.is_(True))
        ),
    )


def current_round(session: Session, experiment_id: int) -> Round | None:
    """The round with the highest index (the one the worker is on or finished last)."""
    return session.scalar(
        select(Round).where(Round.experiment_id == experiment_id).order_by(Round.index.desc()).limit(1)
    )


def metric_rows(
    session: Session,
    experiment_id: int,
    *,
    name: str | None = None,
    since_round: int | None = None,
    offset: int = 0,
    limit: int | None = None,
) -> tuple[list[Metric], int]:
    """Metric rows in round, step, insertion order, and how many match in all.

    ``since_round`` keeps rows with ``round_index >= since_round``; experiment-level rows
    (``round_index`` NULL, e.g. the expert's return) are left out when it is given.
    """
    where = [Metric.experiment_id == experiment_id]
    if name:
        where.append(Metric.name == name)
    if since_round is not None:
        where.append(Metric.round_index >= since_round)
    total = int(session.scalar(select(func.count()).select_from(Metric).where(*where)) or 0)
    # NULL rounds first on both backends (PostgreSQL sorts NULL last by default).
    stmt = (
        select(Metric)
        .where(*where)
        .order_by(Metric.round_index.is_not(None), Metric.round_index, Metric.step.is_not(None), Metric.step, Metric.id)
        .offset(offset)
    )
    if limit is not None:
        stmt = stmt.limit(limit)
    return list(session.scalars(stmt)), total


def latest_by_round(session: Session, experiment_id: int, names: tuple[str, ...]) -> dict[str, dict[int | None, float]]:
    """``{name: {round_index: value}}``: the newest row per (name, round), for per-round plots.

    A worker that resumes a round may write a metric again; the last write wins.
    """
    rows = session.execute(
        select(Metric.name, Metric.round_index, Metric.value)
        .where(Metric.experiment_id == experiment_id, Metric.name.in_(names))
        .order_by(Metric.id)
    )
    out: dict[str, dict[int | None, float]] = {n: {} for n in names}
    for metric_name, round_index, value in rows:
        out[metric_name][round_index] = float(value)
    return out


def latest_values(session: Session, experiment_id: int) -> list[tuple[str, int | None, float, dt.datetime]]:
    """The newest row of every metric name: (name, round_index, value, created_at), by name."""
    newest = (
        select(func.max(Metric.id)).where(Metric.experiment_id == experiment_id).group_by(Metric.name).scalar_subquery()
    )
    rows = session.execute(
        select(Metric.name, Metric.round_index, Metric.value, Metric.created_at)
        .where(Metric.id.in_(newest))
        .order_by(Metric.name)
    )
    return [(n, r, float(v), c) for n, r, v, c in rows]


def labels_per_round(session: Session, experiment_id: int) -> list[tuple[int | None, int]]:
    """Labels counted by the round of their pair (``comparison.round_id``); None = no round."""
    rows = session.execute(
        select(Round.index, func.count(Label.id))
        .select_from(Label)
        .join(Comparison, Comparison.id == Label.comparison_id)
        .outerjoin(Round, Round.id == Comparison.round_id)
        .where(Label.experiment_id == experiment_id)
        .group_by(Round.index)
    )
    result = [(index, int(n)) for index, n in rows]
    return sorted(result, key=lambda r: (r[0] is not None, r[0] or 0))


def labels_per_labeller(session: Session, experiment_id: int) -> list[tuple[str, int]]:
    """(labeller name, labels) for everyone who labelled this experiment, most labels first."""
    rows = session.execute(
        select(Labeller.name, func.count(Label.id))
        .join(Label, Label.labeller_id == Labeller.id)
        .where(Label.experiment_id == experiment_id)
        .group_by(Labeller.id, Labeller.name)
        .order_by(func.count(Label.id).desc(), Labeller.name)
    )
    return [(name, int(n)) for name, n in rows]


@dataclass(frozen=True)
class Agreement:
    """Pairs that at least two labellers answered with a preference, and how many agree.

    An answer is the chosen clip (left/right resolved to a clip id, so it does not matter
    which side each person saw it on) or "equal"; a pair agrees when all its answers are
    the same. cant_tell and skip are not answers here.
    """

    pairs: int
    agreed: int

    @property
    def share(self) -> float | None:
        return self.agreed / self.pairs if self.pairs else None


def agreement(session: Session, experiment_id: int) -> Agreement:
    # 0 stands for "equal": clip ids start at 1.
    outcome = case(
        (Label.choice == "left", Label.left_clip_id),
        (Label.choice == "right", Label.right_clip_id),
        else_=0,
    )
    per_pair = (
        select(
            func.count().label("answers"),
            func.count(func.distinct(outcome)).label("outcomes"),
        )
        .where(Label.experiment_id == experiment_id, Label.choice.in_(PREFERENCE_CHOICES))
        .group_by(Label.comparison_id)
        .having(func.count() >= 2)
        .subquery()
    )
    pairs, agreed = session.execute(
        select(func.count(), func.sum(case((per_pair.c.outcomes == 1, 1), else_=0))).select_from(per_pair)
    ).one()
    return Agreement(pairs=int(pairs or 0), agreed=int(agreed or 0))


def newest_clip(session: Session, experiment_id: int) -> tuple[Clip | None, Round | None]:
    """The latest clip of the latest round that has clips (else the latest clip at all)."""
    row = session.execute(
        select(Clip, Round)
        .join(Round, Round.id == Clip.round_id)
        .where(Clip.experiment_id == experiment_id)
        .order_by(Round.index.desc(), Clip.id.desc())
        .limit(1)
    ).first()
    if row is not None:
        return row[0], row[1]
    clip = session.scalar(select(Clip).where(Clip.experiment_id == experiment_id).order_by(Clip.id.desc()).limit(1))
    return clip, None
