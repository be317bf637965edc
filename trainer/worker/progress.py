"""What the worker reports besides the lease: its phase and progress (which the
heartbeat publishes), its metric rows per round (idempotent on a rerun), and the wall
time of its stages (``seconds_<stage>``)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
from sqlalchemy import delete

from app.contract import metrics as M
from app.db import Database
from app.models import Metric
from trainer.timing import timed

log = logging.getLogger("preflab.worker")


class Progress:
    """The phase (``"round 3: PPO …"``) and its progress (a fraction, asked when the
    heartbeat goes out); ``beat`` publishes them at once on a change of phase."""

    def __init__(self, db: Database, experiment_id: int, name: str, beat: Callable[[], None]) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.name = name
        self.beat = beat
        self.phase = "starting"
        self._progress: Callable[[], float | None] = lambda: None
        self.timings: dict[tuple[int, str], float] = {}

    def set_phase(self, phase: str, progress: Callable[[], float | None] | None = None) -> None:
        if phase != self.phase:
            log.info("[%s] %s", self.name, phase)
        self.phase = phase
        self._progress = progress or (lambda: None)
        self.beat()

    def value(self) -> float | None:
        """The progress of the phase now (None where it cannot say)."""
        try:
            return self._progress()
        except Exception:  # noqa: BLE001 - the heartbeat goes out without progress rather than not at all
            return None

    def put_metrics(self, round_index: int | None, values: dict[str, float | None], step: int | None = None) -> None:
        """Replace this round's metrics of these names (idempotent on re-run)."""
        clean = {k: float(v) for k, v in values.items() if v is not None and np.isfinite(v)}
        if not clean:
            return
        with self.db.session() as s:
            cond = Metric.round_index.is_(None) if round_index is None else Metric.round_index == round_index
            s.execute(
                delete(Metric).where(Metric.experiment_id == self.experiment_id, cond, Metric.name.in_(list(clean)))
            )
            s.add_all(
                Metric(experiment_id=self.experiment_id, round_index=round_index, step=step, name=k, value=v)
                for k, v in clean.items()
            )

    @contextmanager
    def timed(self, round_index: int, name: str) -> Iterator[None]:
        """Record this block's wall time as the round's ``seconds_<name>`` metric (summed)."""
        key = (round_index, name)
        try:
            with timed(self.timings, key):
                yield
        finally:
            try:
                self.put_metrics(round_index, {M.seconds(name): self.timings[key]})
            except Exception as exc:  # noqa: BLE001 - timing is best effort; never fail a stage over it
                log.warning("could not record timing %s: %s", name, exc)
