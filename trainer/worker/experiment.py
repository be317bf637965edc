"""``ExperimentWorker``: one experiment's learning loop (``trainer.run.Run``) run against
the database. It puts the pieces together (the lease, the progress, the clips, the pair
queue, the database label source and events), holds the lease while the loop runs with
a heartbeat thread beside it, and says why it stopped."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from pathlib import Path

from app.contract.layout import experiment_dir
from app.contract.lease import SILENT_BEATS, STALE_AFTER_S, WORKER_HEARTBEAT_S
from app.contract.settings import LearningSettings, resolve
from app.db import Database
from app.models import Experiment
from trainer.run import Run
from trainer.worker.errors import DiskFullError, WorkerStopped, disk_full_cause, disk_full_message
from trainer.worker.events import DatabaseEvents
from trainer.worker.labels import DatabaseLabels
from trainer.worker.lease import Lease
from trainer.worker.pairs import PairQueue
from trainer.worker.paths import ExperimentFiles
from trainer.worker.progress import Progress
from trainer.worker.publish import ClipPublisher

log = logging.getLogger("preflab.worker")


class ExperimentWorker:
    """Runs one experiment's learning loop against the database; ``run()`` until it
    finishes or is stopped."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        *,
        data_dir: Path | None = None,
        worker_id: str | None = None,
        lease_seconds: float = STALE_AFTER_S,
        heartbeat_seconds: float = WORKER_HEARTBEAT_S,
        root: Path | None = None,
    ) -> None:
        """``root``: the run directory (default ``<data>/experiments/<id>``); it must lie
        under the data dir, which clip and segment paths are relative to."""
        self.db = db
        self.experiment_id = experiment_id
        self.data_dir = Path(data_dir or db.settings.data_dir).resolve()
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.heartbeat_seconds = heartbeat_seconds
        with db.read_session() as s:
            exp = s.get(Experiment, experiment_id)
            if exp is None:
                raise ValueError(f"no experiment with id {experiment_id}; see `preflab experiment list`")
            self.env_id = exp.env_id
            self.name = exp.name
            self.config: LearningSettings = resolve(exp.env_id, dict(exp.config or {}))
        self.root = Path(root).resolve() if root is not None else experiment_dir(self.data_dir, experiment_id)
        self.files = ExperimentFiles(self.data_dir, self.root, experiment_id)
        self.stop_event = threading.Event()
        self.max_rounds: int | None = None
        self._deadline: float | None = None
        self._hb_thread: threading.Thread | None = None
        self.progress = Progress(db, experiment_id, self.name, beat=self._beat_safely)
        self.lease = Lease(
            db, experiment_id, self.name, self.worker_id, lease_seconds, self.progress,
            stale_after=SILENT_BEATS * heartbeat_seconds,
        )  # fmt: skip
        self.clips = ClipPublisher(
            db, experiment_id, self.env_id, self.config, self.files, self.progress, self.check_stop
        )
        self.pairs = PairQueue(db, experiment_id, self.name, self.config)
        self.labels = DatabaseLabels(
            db, experiment_id, self.name, self.config, self.files, self.clips, self.pairs, self.progress,
            self.stop_event, self.check_stop,
        )  # fmt: skip
        self.events = DatabaseEvents(
            experiment_id, self.env_id, self.config, self.files, self.clips, self.progress, self._after_round
        )

    # ------------------------------------------------------------------ heartbeat
    def heartbeat(self) -> None:
        """Renew the lease and publish the phase (``Lease.renew``)."""
        self.lease.renew()

    def _beat_safely(self) -> None:
        try:
            self.heartbeat()
        except Exception as exc:  # noqa: BLE001 - a briefly unreachable database must not kill training
            log.warning("heartbeat failed (%s); retrying", exc)

    def _heartbeat_loop(self) -> None:
        while not self.stop_event.wait(self.heartbeat_seconds):
            self._beat_safely()
            if self.lease.lost.is_set():
                return
            try:
                self.labels.top_up()
            except Exception as exc:  # noqa: BLE001 - the next beat tries again
                log.warning("queue top-up failed: %s", exc)

    # ------------------------------------------------------------------ stopping
    def check_stop(self) -> None:
        """Raise if the worker must stop now: its lease is lost, it was asked to, or
        ``max_seconds`` passed."""
        self.lease.check()
        if self.stop_event.is_set():
            raise WorkerStopped("asked to stop")
        if self._deadline is not None and time.monotonic() > self._deadline:
            raise WorkerStopped("max_seconds passed")

    def _after_round(self, r: int) -> None:
        if self.max_rounds is not None and r >= self.max_rounds and r < self.config.rounds:
            raise WorkerStopped(f"stopped after round {r} (--max-rounds)")
        self.check_stop()

    def stop(self) -> None:
        self.stop_event.set()

    # ------------------------------------------------------------------ the loop
    def run(self, max_seconds: float | None = None) -> None:
        """Hold the lease and run the experiment's loop until it finishes, is stopped, or
        ``max_seconds`` pass (a later start continues after the last complete round)."""
        self._deadline = None if max_seconds is None else time.monotonic() + max_seconds
        self.events.finished_run = False
        self.lease.acquire()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self._hb_thread.start()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            Run(self.config, self.root, log=self.progress.set_phase, labels=self.labels, events=self.events).run()
        except WorkerStopped as exc:
            log.info("[%s] %s; the round in progress is redone on the next start", self.name, exc)
        except Exception as exc:
            full = disk_full_cause(exc)
            if full is None:
                raise
            raise self._disk_full(full) from exc
        finally:
            self.stop_event.set()
            if self._hb_thread is not None:
                self._hb_thread.join(timeout=10)
            self.clips.close()
            if not self.lease.lost.is_set():
                try:
                    self.lease.release()
                except Exception as exc:  # noqa: BLE001 - do not hide why the worker stopped
                    log.warning("could not release the lease (%s); it expires by itself", exc)

    @property
    def finished_run(self) -> bool:
        """Whether the last ``run()`` ended with every round done."""
        return self.events.finished_run

    def _disk_full(self, exc: OSError) -> DiskFullError:
        """Say what happened and what to do, in the log and in the worker's phase."""
        phase = self.progress.phase
        message = disk_full_message(exc, phase, self.data_dir, self.files.state_path.name)
        log.error("[%s] %s", self.name, message)
        self.progress.phase = f"disk full: free space under {self.data_dir}, then restart the worker (was: {phase})"
        return DiskFullError(message)
