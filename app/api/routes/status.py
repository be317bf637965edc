"""What the trainer is doing and what it has measured: the status and metrics of an experiment (admin only).

The numbers come from app/stats.py, which the dashboard page and ``preflab status`` use too.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from app import stats
from app.api.deps import AdminUser, ReadSessionDep
from app.api.routes.experiments import get_experiment
from app.models import utcnow

router = APIRouter(prefix="/experiments", tags=["status"])


class WorkerPublic(BaseModel):
    state: str = Field(
        description="never (no worker has reported), alive, stale (holds the lock, heartbeat older than 60 s: "
        "hung or killed) or stopped (exited cleanly)."
    )
    stale: bool
    phase: str | None = Field(description='What the worker is doing, e.g. "PPO round 3".')
    progress: float | None = Field(description="Fraction (0..1) of the current phase done, if reported.")
    heartbeat_at: dt.datetime | None
    heartbeat_age_s: float | None = Field(description="Seconds since the last heartbeat.")
    stale_after_s: float = stats.STALE_AFTER_S
    worker_id: str | None
    lease_until: dt.datetime | None
    info: dict[str, Any]


class RoundPublic(BaseModel):
    index: int
    status: str
    checkpoint_path: str | None
    created_at: dt.datetime
    finished_at: dt.datetime | None


class CountsPublic(BaseModel):
    clips: int
    comparisons: int
    labels: int
    open_pairs: int = Field(description="Ordinary (not gold) comparisons that still want labels.")
    labellers: int = Field(description="Distinct labellers who labelled this experiment.")
    gold_pairs: int = Field(description="Gold comparisons: known answers, offered to every labeller once.")


class StatusPublic(BaseModel):
    experiment_id: int
    name: str
    env_id: str
    status: str
    worker: WorkerPublic
    round: RoundPublic | None = Field(description="The latest round (highest index), if any.")
    counts: CountsPublic
    checked_at: dt.datetime


class MetricPublic(BaseModel):
    round_index: int | None
    step: int | None
    name: str
    value: float
    created_at: dt.datetime


class MetricsPublic(BaseModel):
    data: list[MetricPublic]
    count: int = Field(description="Rows matching the filters in all (data holds one page of them).")


@router.get("/{experiment_id}/status")
def experiment_status(experiment_id: int, _admin: AdminUser, session: ReadSessionDep) -> StatusPublic:
    """The worker's phase and heartbeat, the latest round, and clip/pair/label counts."""
    experiment = get_experiment(session, experiment_id)
    now = utcnow()
    worker = stats.worker_status(session, experiment_id, now=now)
    latest = stats.current_round(session, experiment_id)
    counts = stats.counts(session, experiment_id)
    return StatusPublic(
        experiment_id=experiment.id,
        name=experiment.name,
        env_id=experiment.env_id,
        status=experiment.status,
        worker=WorkerPublic(
            state=worker.state,
            stale=worker.stale,
            phase=worker.phase,
            progress=worker.progress,
            heartbeat_at=worker.heartbeat_at,
            heartbeat_age_s=worker.heartbeat_age_s,
            worker_id=worker.worker_id,
            lease_until=worker.lease_until,
            info=worker.info,
        ),
        round=None
        if latest is None
        else RoundPublic(
            index=latest.index,
            status=latest.status,
            checkpoint_path=latest.checkpoint_path,
            created_at=latest.created_at,
            finished_at=latest.finished_at,
        ),
        counts=CountsPublic(**counts.__dict__),
        checked_at=now,
    )


@router.get("/{experiment_id}/metrics")
def experiment_metrics(
    experiment_id: int,
    _admin: AdminUser,
    session: ReadSessionDep,
    name: str | None = Query(None, max_length=100, description="Only this metric, e.g. true_return_mean."),
    since_round: int | None = Query(None, ge=0, description="Only rounds >= this (drops experiment-level rows)."),
    offset: int = Query(0, ge=0),
    limit: int = Query(10_000, ge=1, le=100_000),
) -> MetricsPublic:
    """The worker's recorded metrics, by round, then step, then insertion order."""
    get_experiment(session, experiment_id)
    rows, total = stats.metric_rows(
        session, experiment_id, name=name or None, since_round=since_round, offset=offset, limit=limit
    )
    return MetricsPublic(
        data=[
            MetricPublic(round_index=m.round_index, step=m.step, name=m.name, value=m.value, created_at=m.created_at)
            for m in rows
        ],
        count=total,
    )
