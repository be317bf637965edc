"""The experiment's lease: one worker at a time per experiment (``worker_state``),
taken at the start, renewed by each heartbeat (which also publishes the phase and
progress), released at the end; a worker whose lease was taken over must stop."""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from typing import Any, cast

from sqlalchemy import CursorResult, select, update
from sqlalchemy.exc import IntegrityError

from app.contract.lease import SILENT_HOLDER_S
from app.db import Database
from app.models import WorkerState, utcnow
from trainer.worker.errors import LostLeaseError, WorkerLockedError
from trainer.worker.progress import Progress

log = logging.getLogger("preflab.worker")


class Lease:
    """``worker_id``'s lease of one experiment, ``lease_seconds`` long from each renewal."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        name: str,
        worker_id: str,
        lease_seconds: float,
        progress: Progress,
        stale_after: float = SILENT_HOLDER_S,
    ) -> None:
        """``stale_after``: seconds without a heartbeat after which another worker's live
        lease is taken to be a dead worker's (a few of its heartbeat periods)."""
        self.db = db
        self.stale_after = stale_after
        self._holder = ""
        self.experiment_id = experiment_id
        self.name = name
        self.worker_id = worker_id
        self.lease_seconds = lease_seconds
        self.progress = progress
        self.lost = threading.Event()

    def acquire(self) -> None:
        """Take the experiment's lease, or raise WorkerLockedError if a live worker holds
        it. A holder whose heartbeat is older than ``stale_after`` stopped beating (it was
        killed, or its machine went away): wait for its lease to run out, then take it, so
        that a worker restarted after a crash resumes instead of failing."""
        for _ in range(5):
            wait = self._take_or_wait()
            if wait is None:
                return
            log.warning("[%s] %s; waiting %.0f s for its lease to expire", self.name, self._holder, wait)
            time.sleep(wait)
        raise WorkerLockedError(f"could not take the lease of experiment {self.name!r}: {self._holder}")

    def _take_or_wait(self) -> float | None:
        """None once the lease is taken; the seconds to wait when a stale holder has it."""
        for _ in range(3):
            try:
                with self.db.session() as s:
                    now = utcnow()
                    row = s.execute(
                        select(WorkerState).where(WorkerState.experiment_id == self.experiment_id).with_for_update()
                    ).scalar_one_or_none()
                    if row is None:
                        row = WorkerState(experiment_id=self.experiment_id)
                        s.add(row)
                    elif (
                        row.worker_id and row.worker_id != self.worker_id and row.lease_until and row.lease_until > now
                    ):
                        left = (row.lease_until - now).total_seconds()
                        silent = (now - row.heartbeat_at).total_seconds() if row.heartbeat_at else float("inf")
                        self._holder = f"worker {row.worker_id} last beat {silent:.0f} s ago"
                        if silent >= self.stale_after:
                            return left + 0.5
                        raise WorkerLockedError(
                            f"experiment {self.name!r} is being trained by worker {row.worker_id} "
                            f"(heartbeat {row.heartbeat_at:%H:%M:%S} UTC); stop it first or wait "
                            f"{left:.0f} s for its lease to expire"
                        )
                    row.worker_id = self.worker_id
                    row.lease_until = now + dt.timedelta(seconds=self.lease_seconds)
                    row.heartbeat_at = now
                    row.phase = "starting"
                    row.progress = None
                return None
            except IntegrityError:  # two workers inserted the row at once: look again
                continue
        raise WorkerLockedError(f"could not take the lease of experiment {self.name!r}")

    def renew(self) -> None:
        """Renew the lease and publish the phase; flags ``lost`` if someone took it."""
        now = utcnow()
        progress = self.progress.value()
        with self.db.session() as s:
            # An UPDATE's result is a CursorResult: it has the rowcount.
            res = cast(
                "CursorResult[Any]",
                s.execute(
                    update(WorkerState)
                    .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                    .values(
                        heartbeat_at=now,
                        lease_until=now + dt.timedelta(seconds=self.lease_seconds),
                        phase=self.progress.phase[:200],
                        progress=progress,
                    )
                ),
            )
            if res.rowcount == 0:
                self.lost.set()

    def release(self) -> None:
        phase = self.progress.phase
        with self.db.session() as s:
            s.execute(
                update(WorkerState)
                .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                .values(
                    worker_id=None,
                    lease_until=None,
                    phase=phase if phase.startswith("finished") else f"stopped ({phase})"[:200],
                    progress=None,
                    heartbeat_at=utcnow(),
                )
            )

    def check(self) -> None:
        if self.lost.is_set():
            raise LostLeaseError(f"worker {self.worker_id} lost the lease of experiment {self.name!r}")
