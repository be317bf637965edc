"""The trainer worker: the learning loop (``trainer.run.Run``) run for one experiment of
the database, the labels coming from its labellers.

The worker is three things around the loop, which it runs unchanged with the
experiment's resolved settings (``app.contract.settings.resolve``):

- **the lease**: one worker at a time per experiment (``worker_state``), renewed by a
  heartbeat thread that also publishes the worker's phase and progress;
- **the database label source** (``LabelSource``): a round's segments become MP4 clips
  and clip rows, the round's pairs (chosen as the in-process run chooses them) become
  comparison rows, and the round waits until its labels arrive (or the timeout, with at
  least ``min_labels``), topping the queue up from the round's clips meanwhile;
- **the database events** (``RunEvents``): each finished round's metrics and round rows
  for the dashboard, and at the end the policy to ship (``best_policy.json``).

The experiment's directory is an ordinary run directory (``<data>/experiments/<id>``:
config.json, state.json, metrics.csv, labels.csv, checkpoints/round_NNN), so a worker
killed at any point continues from its last complete round, and its round's clips,
pairs and labels are reused (the clips and segments by key, the labels by id cursor).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete, exists, func, select, update
from sqlalchemy.exc import IntegrityError

from app.contract.settings import LearningSettings, resolve
from app.db import Database
from app.models import Assignment, Clip, Comparison, Experiment, Label, Metric, Round, WorkerState, utcnow
from trainer.files import atomic_write_bytes
from trainer.labels import SKIP, USABLE_CHOICES
from trainer.loop.events import RunEvents
from trainer.loop.rundir import SELECTION_FILE
from trainer.loop.sources import Answer, LabelSource, Preview
from trainer.run import Run
from trainer.types import Segment

log = logging.getLogger("preflab.worker")

USABLE = tuple(sorted(USABLE_CHOICES))
BEST_POLICY_FILE = "best_policy.json"
PICK_METHOD = "learned reward PPO trains on, over whole deterministic episodes"


def experiment_dir(data_dir: Path | str, experiment_id: int) -> Path:
    """Where the worker keeps one experiment's run directory (``<data>/experiments/<id>``);
    ``preflab policy export`` finds policies through it."""
    return Path(data_dir).resolve() / "experiments" / str(experiment_id)


def round_policy_dir(root: Path, r: int) -> Path:
    """Round r's policy directory under an experiment directory (policy 0 is the BC clone)."""
    return root / "checkpoints" / f"round_{r:03d}"


class WorkerStopped(Exception):
    """The worker was asked to stop (signal, ``max_seconds``, ``max_rounds``); the round in
    progress is redone when it starts again."""


class WorkerLockedError(RuntimeError):
    """Another live worker holds this experiment."""


class LostLeaseError(RuntimeError):
    """This worker's lease was taken over (it stalled past the lease); it must stop."""


class DiskFullError(RuntimeError):
    """The disk ran out of space while the worker wrote a file; it stopped, nothing lost."""


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


def disk_full_cause(exc: BaseException | None) -> OSError | None:
    """The "no space left" / "quota exceeded" OSError behind ``exc``, if that is what it is."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in _DISK_FULL:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def atomic_write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(data, indent=2).encode())  # a full disk leaves no partial file


def atomic_dir(final: Path, build: Callable[[Path], None]) -> Path:
    """Build a directory under a temporary name, then rename it into place."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    try:
        build(tmp)
        if final.exists():  # a previous attempt finished after all: keep the complete one
            shutil.rmtree(tmp)
        else:
            tmp.rename(final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


class ExperimentWorker(LabelSource, RunEvents):
    """Runs one experiment's learning loop against the database; ``run()`` until it
    finishes or is stopped."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        *,
        data_dir: Path | None = None,
        worker_id: str | None = None,
        lease_seconds: float = 60.0,
        heartbeat_seconds: float = 5.0,
        root: Path | None = None,
    ) -> None:
        """``root``: the run directory (default ``<data>/experiments/<id>``); it must lie
        under the data dir, which clip and segment paths are relative to."""
        self.db = db
        self.experiment_id = experiment_id
        self.data_dir = Path(data_dir or db.settings.data_dir).resolve()
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.lease_seconds = lease_seconds
        self.heartbeat_seconds = heartbeat_seconds
        with db.read_session() as s:
            exp = s.get(Experiment, experiment_id)
            if exp is None:
                raise ValueError(f"no experiment with id {experiment_id}; see `preflab experiment list`")
            self.env_id = exp.env_id
            self.name = exp.name
            self.config: LearningSettings = resolve(exp.env_id, dict(exp.config or {}))
        self.root = Path(root).resolve() if root is not None else experiment_dir(self.data_dir, experiment_id)
        self.state_path = self.root / "state.json"
        self.stop_event = threading.Event()
        self.lost_lease = threading.Event()
        self.max_rounds: int | None = None
        self._deadline: float | None = None
        self._phase = "starting"
        self._progress: Callable[[], float | None] = lambda: None
        self._hb_thread: threading.Thread | None = None
        self._renderer: Any = None
        self._pairs_lock = threading.RLock()  # publishing pairs, and deciding how many (top_up)
        self._cursor = 0
        self._fits: list[tuple[int, datetime]] = []  # (newest label id, when) of this round's live fits
        self._waiting: tuple[int, int, list[int], list[Segment], int] | None = None
        self._round_segments: dict[int, list[Segment]] = {}
        self.timings: dict[tuple[int, str], float] = {}

    # ------------------------------------------------------------------ paths
    def policy_dir(self, r: int) -> Path:
        return round_policy_dir(self.root, r)

    def segments_dir(self, p: int) -> Path:
        """Policy p's clip segments (its clips are labelled in round p + 1)."""
        return self.root / "segments" / f"policy_{p:03d}"

    def clip_rel(self, p: int, i: int) -> str:
        return f"clips/{self.experiment_id}/r{p:03d}_{i:03d}.mp4"

    # ------------------------------------------------------------------ lease + heartbeat
    def acquire(self) -> None:
        """Take the experiment's lease, or raise WorkerLockedError if a live worker holds it."""
        import datetime as dt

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
                        raise WorkerLockedError(
                            f"experiment {self.name!r} is being trained by worker {row.worker_id} "
                            f"(heartbeat {row.heartbeat_at:%H:%M:%S} UTC); stop it first or wait "
                            f"{(row.lease_until - now).total_seconds():.0f} s for its lease to expire"
                        )
                    row.worker_id = self.worker_id
                    row.lease_until = now + dt.timedelta(seconds=self.lease_seconds)
                    row.heartbeat_at = now
                    row.phase = "starting"
                    row.progress = None
                return
            except IntegrityError:  # two workers inserted the row at once: look again
                continue
        raise WorkerLockedError(f"could not take the lease of experiment {self.name!r}")

    def heartbeat(self) -> None:
        """Renew the lease and publish the phase; flags ``lost_lease`` if someone took it."""
        import datetime as dt

        now = utcnow()
        try:
            progress = self._progress()
        except Exception:  # noqa: BLE001 - the heartbeat goes out without progress rather than not at all
            progress = None
        with self.db.session() as s:
            res = s.execute(
                update(WorkerState)
                .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                .values(
                    heartbeat_at=now,
                    lease_until=now + dt.timedelta(seconds=self.lease_seconds),
                    phase=self._phase[:200],
                    progress=progress,
                )
            )
            if res.rowcount == 0:
                self.lost_lease.set()

    def release(self) -> None:
        with self.db.session() as s:
            s.execute(
                update(WorkerState)
                .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                .values(
                    worker_id=None,
                    lease_until=None,
                    phase=self._phase if self._phase.startswith("finished") else f"stopped ({self._phase})"[:200],
                    progress=None,
                    heartbeat_at=utcnow(),
                )
            )

    def set_phase(self, phase: str, progress: Callable[[], float | None] | None = None) -> None:
        if phase != self._phase:
            log.info("[%s] %s", self.name, phase)
        self._phase = phase
        self._progress = progress or (lambda: None)
        self._beat_safely()

    def _beat_safely(self) -> None:
        try:
            self.heartbeat()
        except Exception as exc:  # noqa: BLE001 - a briefly unreachable database must not kill training
            log.warning("heartbeat failed (%s); retrying", exc)

    def _heartbeat_loop(self) -> None:
        while not self.stop_event.wait(self.heartbeat_seconds):
            self._beat_safely()
            if self.lost_lease.is_set():
                return
            try:
                self.top_up()
            except Exception as exc:  # noqa: BLE001 - the next beat tries again
                log.warning("queue top-up failed: %s", exc)

    @contextmanager
    def timed(self, round_index: int, name: str) -> Iterator[None]:
        """Record this block's wall time as the round's ``seconds_<name>`` metric (summed)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            key = (round_index, name)
            self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0
            try:
                self.put_metrics(round_index, {f"seconds_{name}": self.timings[key]})
            except Exception as exc:  # noqa: BLE001 - timing is best effort; never fail a stage over it
                log.warning("could not record timing %s: %s", name, exc)

    def check_lease(self) -> None:
        if self.lost_lease.is_set():
            raise LostLeaseError(f"worker {self.worker_id} lost the lease of experiment {self.name!r}")

    # ------------------------------------------------------------------ database helpers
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

    def round_row(self, r: int, checkpoint: Path | None = None, status: str | None = None) -> int:
        with self.db.session() as s:
            row = s.scalar(select(Round).where(Round.experiment_id == self.experiment_id, Round.index == r))
            if row is None:
                row = Round(experiment_id=self.experiment_id, index=r)
                s.add(row)
            if checkpoint is not None:
                row.checkpoint_path = str(checkpoint.relative_to(self.data_dir))
            if status is not None:
                row.status = status
                if status == "done":
                    row.finished_at = utcnow()
            s.flush()
            return row.id

    def open_pairs(self, s: Any) -> int:
        """Pairs still wanting labels that nobody has skipped: the queue the backlog bounds
        and the top-up refills. A skipped pair stays open for other labellers but is not
        counted, or a lone labeller who skips would be left with nothing new to label."""
        return int(s.scalar(self._open_pairs_query()) or 0)

    def _open_pairs_query(self) -> Any:
        return (
            select(func.count())
            .select_from(Comparison)
            .where(
                Comparison.experiment_id == self.experiment_id,
                Comparison.labels_done < Comparison.labels_wanted,
                ~exists().where(Label.comparison_id == Comparison.id, Label.choice == SKIP),
            )
        )

    def _usable_query(self, cursor: int) -> Any:
        """Count of this experiment's usable labels with id > cursor."""
        return (
            select(func.count())
            .select_from(Label)
            .where(Label.experiment_id == self.experiment_id, Label.id > cursor, Label.choice.in_(USABLE))
        )

    def _usable_and_open(self, cursor: int) -> tuple[int, int]:
        """(usable labels with id > cursor, open pairs), read in one statement, so in one
        snapshot: a label and its pair's ``labels_done`` are written in one transaction."""
        with self.db.read_session() as s:
            query = select(self._usable_query(cursor).scalar_subquery(), self._open_pairs_query().scalar_subquery())
            n, open_now = s.execute(query).one()
        return int(n or 0), int(open_now or 0)

    def usable_labels_after(self, cursor: int) -> tuple[int, int]:
        """(count of usable labels with cursor < id ≤ top, top): top is the newest label id
        when asked. The count is bounded by top, so a label landing between the two reads
        is neither counted nor used before the next look."""
        with self.db.read_session() as s:
            top = int(s.scalar(select(func.max(Label.id)).where(Label.experiment_id == self.experiment_id)) or 0)
            n = s.scalar(self._usable_query(cursor).where(Label.id <= top))
        return int(n or 0), top

    def insert_comparisons(self, round_id: int, pairs: list[tuple[int, int, float]]) -> int:
        """Insert (clip_a, clip_b, priority) pairs not already present; returns how many were new."""
        if not pairs:
            return 0
        cfg = self.config
        ids = sorted({p[0] for p in pairs} | {p[1] for p in pairs})
        with self.db.session() as s:
            existing = {
                tuple(row)
                for row in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(
                        Comparison.experiment_id == self.experiment_id,
                        Comparison.clip_a_id.in_(ids),
                        Comparison.clip_b_id.in_(ids),
                    )
                )
            }
            new = [
                Comparison(
                    experiment_id=self.experiment_id,
                    clip_a_id=a,
                    clip_b_id=b,
                    round_id=round_id,
                    priority=float(priority),
                    labels_wanted=cfg.labels_per_pair,
                )
                for a, b, priority in pairs
                if (a, b) not in existing and (b, a) not in existing
            ]
            s.add_all(new)
        return len(new)

    def _renderer_for(self) -> Any:
        if self._renderer is None:
            from trainer.render import Renderer

            self._renderer = Renderer(self.env_id, width=self.config.clip_width, height=self.config.clip_height)
        return self._renderer

    def insert_clips(self, r: int, round_id: int, files: list[Path], segments: list[Segment]) -> list[int]:
        keys = [f"r{r:03d}_{i:03d}" for i in range(len(files))]
        with self.db.session() as s:
            have = dict(
                s.execute(
                    select(Clip.key, Clip.id).where(Clip.experiment_id == self.experiment_id, Clip.key.in_(keys))
                ).all()
            )
            for i, (path, seg) in enumerate(zip(files, segments)):
                if keys[i] in have:
                    continue
                clip = Clip(
                    experiment_id=self.experiment_id,
                    round_id=round_id,
                    key=keys[i],
                    video_path=self.clip_rel(r, i),
                    segment_path=str(path.relative_to(self.data_dir)),
                    n_steps=seg.n_steps,
                    fps=self.config.clip_fps,
                    true_return=seg.true_return,
                    info={"round": r, "checkpoint": f"round_{r:03d}", "start": seg.meta.get("start")},
                )
                s.add(clip)
                s.flush()
                have[keys[i]] = clip.id
        return [have[k] for k in keys]

    def publish_pairs(
        self,
        r: int,
        round_id: int,
        clip_ids: list[int],
        segments: list[Segment],
        n_pairs: int,
        model: Any = None,
        rng: np.random.Generator | None = None,
    ) -> int:
        """Choose up to ``n_pairs`` new pairs among policy ``r``'s clips and insert them,
        ranked by ``model``'s disagreement (the reward model the pairs are chosen by)."""
        with self._pairs_lock:  # the heartbeat thread tops up too
            return self._publish_pairs(r, round_id, clip_ids, segments, n_pairs, model, rng)

    def _publish_pairs(
        self,
        r: int,
        round_id: int,
        clip_ids: list[int],
        segments: list[Segment],
        n_pairs: int,
        model: Any,
        rng: np.random.Generator | None,
    ) -> int:
        # The new pairs are committed before the stale ones are retired, in a separate
        # transaction: retiring first left labellers with "nothing to label" until the
        # insert landed (8-61 of ~1,450 asks around round changes on PostgreSQL, found by
        # benchmarks/bench_load.py). Between the two commits both rounds' pairs are open,
        # newest first by priority, so the backlog may briefly exceed ``max_backlog`` by
        # the pairs about to be retired; the room is planned as if they were gone already.
        # A worker killed between the commits inserts no pair twice when it publishes
        # again (this round's pairs are excluded, and inserts skip existing clip pairs),
        # and the retirement it then does deletes only pairs nobody has touched.
        from trainer.reward_model import pair_disagreement, select_pairs

        cfg = self.config
        with self.db.read_session() as s:
            # Open first, then retirable: a label or claim landing in between only shrinks the room.
            open_now = self.open_pairs(s)
            retirable = int(s.scalar(select(func.count()).select_from(Comparison).where(*self._stale(round_id))) or 0)
            room = cfg.max_backlog - (open_now - retirable)
            index = {cid: i for i, cid in enumerate(clip_ids)}
            taken = {
                (index[a], index[b])
                for a, b in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(Comparison.round_id == round_id)
                )
                if a in index and b in index
            }
        n = min(n_pairs, room)
        added = 0
        if n > 0:
            rng = rng if rng is not None else np.random.default_rng([cfg.seed, r, len(taken)])
            strategy = cfg.query_strategy if model is not None else "uniform"
            pairs = select_pairs(
                model, segments, n, rng=rng, candidates_factor=cfg.candidates_factor, strategy=strategy, exclude=taken
            )
            prio = pair_disagreement(model, segments, pairs) if model is not None else np.zeros(len(pairs))
            # Newer rounds first; within a round, most-disagreed first.
            rows = [(clip_ids[i], clip_ids[j], r * 10.0 + float(p)) for (i, j), p in zip(pairs, prio)]
            added = self.insert_comparisons(round_id, rows)
        if retirable:  # else nothing is stale, and nothing can push the backlog past its bound
            self.retire_stale_pairs(round_id, trim=added)
        return added

    def _unstarted(self) -> tuple[Any, ...]:
        """Pairs nobody has touched (no lease, no label, not gold): safe to delete."""
        return (
            Comparison.experiment_id == self.experiment_id,
            Comparison.is_gold == False,  # noqa: E712  (gold pairs stay until labelled)
            Comparison.labels_done == 0,
            ~exists().where(Assignment.comparison_id == Comparison.id),
            ~exists().where(Label.comparison_id == Comparison.id),
        )

    def _stale(self, round_id: int) -> tuple[Any, ...]:
        """Unstarted pairs of rounds other than ``round_id``: a stale policy's, to retire."""
        return (*self._unstarted(), Comparison.round_id != round_id)

    def _delete_unclaimed(self, s: Any, where: tuple[Any, ...], limit: int | None = None, order: Any = ()) -> int:
        """Delete the pairs matching ``where`` that no labeller is claiming; returns how many.

        On PostgreSQL a labeller may be claiming one of these pairs right now (its row
        locked, its assignment not yet committed): a plain DELETE waited for that lock,
        deleted the pair anyway, and the cascade took the new assignment with it (the
        labeller's answer then got a 404; found by benchmarks/bench_load.py). So lock the
        pairs nobody is claiming (SKIP LOCKED, as app/assignment.py claims), then delete
        them with the conditions re-checked in a new statement, which sees every claim
        committed before our locks. SQLite holds the write lock already."""
        query = select(Comparison.id).where(*where).order_by(*order)
        if limit is not None:
            query = query.limit(limit)
        ids = s.scalars(query.with_for_update(skip_locked=True)).all()
        if not ids:
            return 0
        return int(s.execute(delete(Comparison).where(Comparison.id.in_(ids), *where)).rowcount or 0)

    def retire_stale_pairs(self, round_id: int, trim: int = 0) -> int:
        """Delete earlier rounds' unstarted pairs (called after this round's pairs are in).

        A stale pair a labeller claimed after the publish planned its room survives (a
        claimed pair is never deleted) and would push the backlog past ``max_backlog``;
        up to ``trim`` of this round's unstarted pairs, the lowest-priority ones, then go
        instead, so the bound holds once the stale pairs are gone. ``trim`` is the number
        just inserted: only they can have caused the excess. Returns the pairs retired."""
        with self.db.session() as s:
            retired = self._delete_unclaimed(s, self._stale(round_id))
            excess = min(trim, self.open_pairs(s) - self.config.max_backlog)
            if excess > 0:
                fresh = (*self._unstarted(), Comparison.round_id == round_id)
                order = (Comparison.priority.asc(), Comparison.id.desc())
                dropped = self._delete_unclaimed(s, fresh, limit=excess, order=order)
                log.info(
                    "[%s] stale pairs claimed during the publish; dropped %d new pairs to keep the backlog bound",
                    self.name,
                    dropped,
                )
        return retired

    def _record_latency(self, r: int, cursor: int, upto: int) -> None:
        """Seconds from each label in (cursor, upto] landing to the first reward fit that
        used it: a live fit's end, or the round's own fit's start (it follows at once)."""
        with self.db.read_session() as s:
            landed = s.execute(
                select(Label.id, Label.created_at).where(
                    Label.experiment_id == self.experiment_id, Label.id > cursor, Label.id <= upto
                )
            ).all()
        fits = [*self._fits, (upto, utcnow())]
        waits = [(next(at for top, at in fits if top >= i) - t).total_seconds() for i, t in landed]
        if waits:
            self.put_metrics(
                r,
                {
                    "label_to_model_mean_s": float(np.mean(waits)),
                    "label_to_model_p90_s": float(np.percentile(waits, 90)),
                    "label_to_model_max_s": float(np.max(waits)),
                },
            )

    # ------------------------------------------------------------------ the label source
    def restore(self, state: dict[str, Any]) -> None:
        self._cursor = int(state.get("label_cursor", 0))

    def state(self) -> dict[str, Any]:
        return {"label_cursor": self._cursor}

    def round_segments(self, r: int, rolled: list[Segment]) -> list[Segment]:
        return self._round_segments.get(r, rolled)

    def collect(
        self,
        r: int,
        segments: list[Segment],
        n: int,
        reward_model: Any,
        rng: np.random.Generator,
        preview: Preview | None = None,
    ) -> list[Answer]:
        """Publish round ``r``'s clips and pairs, wait for its ``n`` usable labels, and
        return every label that arrived since the last round (usable or not)."""
        p = r - 1  # the policy whose clips round r labels
        segments = self._save_segments(p, segments)
        self._round_segments[r] = segments
        clip_ids, round_id = self._publish_clips(p, segments)
        with self.db.read_session() as s:
            published = s.scalar(select(func.count()).select_from(Comparison).where(Comparison.round_id == round_id))
        if not published:  # a round started again keeps the pairs it published
            with self.timed(p, "query_selection"):
                # The same draw as the in-process run's: the same segments give the same pairs.
                self.publish_pairs(p, round_id, clip_ids, segments, self._pairs_for(n), reward_model, rng)
        self._waiting = (p, round_id, clip_ids, segments, n)
        self._fits = []
        try:
            top = self._wait_for_labels(r, n, preview if self.config.preview_fits else None)
        finally:
            self._waiting = None
        answers = self._answers(self._cursor, top)
        self._record_latency(p, self._cursor, top)
        self._cursor = top
        self.set_phase(f"round {r}: fitting the reward model on {len(answers)} new labels")
        return answers

    def _pairs_for(self, labels: int) -> int:
        per = self.config.labels_per_pair
        return -(-max(0, labels) // per)

    def _save_segments(self, p: int, rolled: list[Segment]) -> list[Segment]:
        """Policy p's segments, saved once (a restarted round reuses the saved ones: its
        clips show them)."""
        seg_dir = self.segments_dir(p)
        if not seg_dir.exists():

            def build(tmp: Path) -> None:
                tmp.mkdir(parents=True)
                for i, seg in enumerate(rolled):
                    seg.save(tmp / f"r{p:03d}_{i:03d}.npz")

            atomic_dir(seg_dir, build)
        return [Segment.load(f) for f in sorted(seg_dir.glob("*.npz"))]

    def _publish_clips(self, p: int, segments: list[Segment]) -> tuple[list[int], int]:
        """Render policy p's clips (those not rendered yet) and insert their rows."""
        files = sorted(self.segments_dir(p).glob("*.npz"))
        renderer = self._renderer_for()
        done = [0]
        self.set_phase(f"round {p + 1}: rendering {len(files)} clips", lambda: done[0] / max(1, len(files)))
        with self.timed(p, "render"):
            for i, seg in enumerate(segments):
                out = self.data_dir / self.clip_rel(p, i)
                if not out.exists():
                    out.parent.mkdir(parents=True, exist_ok=True)
                    renderer.render_segment(seg, out, fps=self.config.clip_fps)
                done[0] = i + 1
                self._check_stop()
        with self.timed(p, "database"):
            round_id = self.round_row(p, checkpoint=self.policy_dir(p))
            clip_ids = self.insert_clips(p, round_id, files, segments)
        return clip_ids, round_id

    def _wait_for_labels(self, r: int, n: int, preview: Preview | None = None) -> int:
        """Poll until ``n`` usable labels arrived after the cursor (or, after
        ``label_timeout_s``, at least ``min_labels``); returns the newest label id.
        Meanwhile, whenever labels came since the last look, ``preview`` refits a copy of
        the reward model on them (the live fit), and the next look follows at once."""
        cfg = self.config
        started = time.time()
        previewed = self._cursor
        while True:
            self._check_stop()
            n_new, top = self.usable_labels_after(self._cursor)
            waited = time.time() - started
            if n_new >= n or (waited >= cfg.label_timeout_s and n_new >= cfg.min_labels):
                self.put_metrics(r - 1, {"seconds_wait": waited})
                return top
            # Shown capped at the round's target: labels past it count towards the next round.
            shown = min(n_new, n)
            self.set_phase(
                f"round {r}: waiting for labels ({shown}/{n} usable)", lambda done=n_new: min(1.0, done / max(1, n))
            )
            self.top_up()
            if preview is not None and n_new and top > previewed:
                self._preview(r, preview, top, n_new)
                previewed = top
                continue
            self.stop_event.wait(cfg.poll_seconds)

    def _preview(self, r: int, preview: Preview, top: int, n_new: int) -> None:
        """The live fit on the labels up to ``top``: its validation accuracy goes to the
        dashboard, its time to the label → model latency."""
        with self.timed(r - 1, "reward_preview"):
            fit = preview(self._answers(self._cursor, top))
        self._fits.append((top, utcnow()))
        if fit is not None:
            self.put_metrics(r - 1, {"preview_labels": n_new, "preview_val_acc": fit.val_acc})

    def top_up(self) -> int:
        """While a round waits: keep as many of its pairs open as its labels still need
        (a skipped pair no longer counts as open), never more: the label budget holds."""
        waiting = self._waiting
        if waiting is None:
            return 0
        p, round_id, clip_ids, segments, n = waiting
        # The main loop and the heartbeat thread both top up: one decides at a time, and it
        # reads the labels in and the pairs open in one statement (one snapshot): read apart,
        # a label landing between them was counted as neither, and one pair too many opened.
        with self._pairs_lock:
            n_new, open_now = self._usable_and_open(self._cursor)
            missing = self._pairs_for(n - n_new) - open_now
            if missing <= 0:
                return 0
            from trainer.reward_model import RewardModel

            model_dir = self.policy_dir(p) / "reward_model"
            model = RewardModel.load(model_dir) if (model_dir / "reward_model.json").exists() else None
            added = self.publish_pairs(p, round_id, clip_ids, segments, missing, model)
        if added:
            log.info("[%s] topped the queue up with %d pairs", self.name, added)
        return added

    def _answers(self, cursor: int, upto: int) -> list[Answer]:
        """Every label with cursor < id ≤ upto, oldest first, as the loop's answers (a
        label on a clip without a segment file, inserted by hand, cannot be trained on)."""
        with self.db.read_session() as s:
            rows = s.execute(
                select(Label.left_clip_id, Label.right_clip_id, Label.choice)
                .where(Label.experiment_id == self.experiment_id, Label.id > cursor, Label.id <= upto)
                .order_by(Label.id)
            ).all()
            clip_ids = {c for row in rows for c in row[:2]}
            paths = dict(s.execute(select(Clip.id, Clip.segment_path).where(Clip.id.in_(clip_ids))).all())
        base = self.root / "segments"
        names: dict[int, str] = {}
        for cid, rel in paths.items():
            if rel and (self.data_dir / rel).is_file() and (self.data_dir / rel).is_relative_to(base):
                names[cid] = str((self.data_dir / rel).relative_to(base))
        return [Answer(names[a], names[b], choice) for a, b, choice in rows if a in names and b in names]

    # ------------------------------------------------------------------ the events
    def round_done(self, r: int, row: dict[str, Any], state: dict[str, Any]) -> None:
        """Mirror round r's metrics to the database for the dashboard: the fit's at the
        labelled policy's round (r − 1), the new policy's true return at r."""
        if r == 0:
            values = {"expert_return": state.get("expert_return")}
            if self.config.method != "pref_only":
                values["bc_return"] = row["true_return_mean"]
            self.put_metrics(None, values)
        else:
            fit = {
                "reward_val_acc": row.get("reward_val_acc"),
                "reward_val_loss": row.get("reward_val_loss"),
                "reward_train_loss": row.get("train_loss"),
                "return_corr": row.get("return_corr"),
                "labels_total": row.get("labels"),
                "usable_labels": row.get("usable_labels"),
            }
            self.put_metrics(r - 1, {k: _number(v) for k, v in fit.items()})
            self.round_row(r - 1, status="done")
        self.round_row(r, checkpoint=self.policy_dir(r))
        # Where the round's time went (trainer.run: bc, rollout, fit, ppo, evaluate), beside
        # the worker's own stages (render, database, query_selection, reward_preview, wait).
        self.put_metrics(r, {k: float(v) for k, v in row.items() if k.startswith("seconds_")})
        self.put_metrics(
            r,
            {
                "true_return_mean": row["true_return_mean"],
                "true_return_std": row["true_return_std"],
                "env_steps": float(row["env_steps"]),
                "normalized_return": _number(row.get("normalized_return")),
            },
        )
        self.set_phase(f"round {r} of {self.config.rounds} done: true return {row['true_return_mean']:.0f}")
        if self.max_rounds is not None and r >= self.max_rounds and r < self.config.rounds:
            raise WorkerStopped(f"stopped after round {r} (--max-rounds)")
        self._check_stop()

    def finished(self, out: Path, state: dict[str, Any]) -> None:
        """Say which policy the experiment ships and why (``best_policy.json``)."""
        path = out / SELECTION_FILE
        if not path.exists():  # bc_only / true_reward: the last policy
            shipped, why = int(state["completed_round"]), "the last round's (no learned reward to choose by)"
            pick: dict[str, Any] = {"round": shipped, "method": "last round"}
        else:
            selection = json.loads(path.read_text())
            chosen = selection.get("ppo_reward_pick") or selection
            shipped = int(chosen["round"])
            why = "the one the learned reward prefers over whole deterministic episodes"
            pick = {
                "round": shipped,
                "scores": chosen.get("scores"),
                "reward_model_round": selection.get("reward_model_round"),
                "method": PICK_METHOD,
                "true_return_mean": chosen.get("true_return_mean"),
                "normalized_return": chosen.get("normalized_return"),
            }
        atomic_write_json(out / BEST_POLICY_FILE, {**pick, "experiment_id": self.experiment_id, "env_id": self.env_id})
        self.put_metrics(None, {"best_round": float(shipped)})
        self._finished = True
        self.set_phase(
            f"finished: {self.config.rounds} rounds, {self.config.labels} labels; ships round {shipped}'s policy, {why}"
        )

    # ------------------------------------------------------------------ the loop
    def _check_stop(self) -> None:
        self.check_lease()
        if self.stop_event.is_set():
            raise WorkerStopped("asked to stop")
        if self._deadline is not None and time.monotonic() > self._deadline:
            raise WorkerStopped("max_seconds passed")

    def _log(self, line: str) -> None:
        self.set_phase(line)

    def run(self, max_seconds: float | None = None) -> None:
        """Hold the lease and run the experiment's loop until it finishes, is stopped, or
        ``max_seconds`` pass (a later start continues after the last complete round)."""
        self._deadline = None if max_seconds is None else time.monotonic() + max_seconds
        self._finished = False
        self.acquire()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self._hb_thread.start()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            Run(self.config, self.root, log=self._log, labels=self, events=self).run()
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
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
            if not self.lost_lease.is_set():
                try:
                    self.release()
                except Exception as exc:  # noqa: BLE001 - do not hide why the worker stopped
                    log.warning("could not release the lease (%s); it expires by itself", exc)

    @property
    def finished_run(self) -> bool:
        """Whether the last ``run()`` ended with every round done."""
        return bool(getattr(self, "_finished", False))

    def _disk_full(self, exc: OSError) -> DiskFullError:
        """Say what happened and what to do, in the log and in the worker's phase."""
        phase = self._phase
        message = (
            f"the disk is full: no space left writing {exc.filename or 'under ' + str(self.data_dir)} ({phase}). "
            f"Nothing was lost: every stage writes to a temporary name and renames it into place, "
            f"so the last complete checkpoint and {self.state_path.name} are intact and this step "
            f"is redone when the worker starts again. Free space on the disk holding "
            f"{self.data_dir} (e.g. delete finished experiments' directories), then start the worker again."
        )
        log.error("[%s] %s", self.name, message)
        self._phase = f"disk full: free space under {self.data_dir}, then restart the worker (was: {phase})"
        return DiskFullError(message)

    def stop(self) -> None:
        self.stop_event.set()


def _number(value: Any) -> float | None:
    """A metrics-row value as a float (None where empty)."""
    if value is None or value == "":
        return None
    return float(value)
