"""The database label source: a round's segments become clips (``publish``), its pairs
comparison rows (``pairs``), and the round waits until its labels arrive (or the
timeout, with at least ``min_labels``), refitting a copy of the reward model on the
labels so far meanwhile (the live fit) and topping the queue up from the round's clips.
Labels are read by id after a cursor, kept in the run's state."""

from __future__ import annotations

import csv
import logging
import threading
import time
from collections.abc import Callable
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import func, select

from app.contract import metrics as M
from app.contract.choices import USABLE_CHOICES
from app.contract.layout import LABEL_LATENCY_FILE
from app.contract.settings import LearningSettings
from app.db import Database
from app.models import Clip, Comparison, Label, utcnow
from app.quality import labeller_weights
from trainer.loop.sources import Answer, LabelSource, Preview
from trainer.types import Segment
from trainer.worker.pairs import PairQueue
from trainer.worker.paths import ExperimentFiles
from trainer.worker.progress import Progress
from trainer.worker.publish import ClipPublisher

log = logging.getLogger("preflab.worker")

USABLE = tuple(sorted(USABLE_CHOICES))


class DatabaseLabels(LabelSource):
    """A round's labels from the experiment's labellers, through the database."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        name: str,
        config: LearningSettings,
        files: ExperimentFiles,
        clips: ClipPublisher,
        pairs: PairQueue,
        progress: Progress,
        stop_event: threading.Event,
        check_stop: Callable[[], None],
    ) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.name = name
        self.config = config
        self.files = files
        self.clips = clips
        self.pairs = pairs
        self.progress = progress
        self.stop_event = stop_event
        self.check_stop = check_stop
        self._cursor = 0
        self._fits: list[tuple[int, datetime]] = []  # (newest label id, when) of this round's live fits
        self._waiting: tuple[int, int, list[int], list[Segment], int] | None = None
        self._round_segments: dict[int, list[Segment]] = {}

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
        segments = self.clips.save_segments(p, segments)
        self._round_segments[r] = segments
        clip_ids, round_id = self.clips.publish_clips(p, segments)
        with self.db.read_session() as s:
            published = s.scalar(select(func.count()).select_from(Comparison).where(Comparison.round_id == round_id))
        if not published:  # a round started again keeps the pairs it published
            with self.progress.timed(p, "query_selection"):
                # The same draw as the in-process run's: the same segments give the same pairs.
                self.pairs.publish_pairs(p, round_id, clip_ids, segments, self._pairs_for(n), reward_model, rng)
        self._waiting = (p, round_id, clip_ids, segments, n)
        self._fits = []
        try:
            top = self._wait_for_labels(r, n, preview if self.config.preview_fits else None)
        finally:
            self._waiting = None
        answers = self._answers(self._cursor, top)
        self._record_latency(p, self._cursor, top)
        self._cursor = top
        self.progress.set_phase(f"round {r}: fitting the reward model on {len(answers)} new labels")
        return answers

    def _pairs_for(self, labels: int) -> int:
        per = self.config.labels_per_pair
        return -(-max(0, labels) // per)

    def _wait_for_labels(self, r: int, n: int, preview: Preview | None = None) -> int:
        """Poll until ``n`` usable labels arrived after the cursor (or, after
        ``label_timeout_s``, at least ``min_labels``); returns the newest label id.
        Meanwhile, whenever labels came since the last look, ``preview`` refits a copy of
        the reward model on them (the live fit), and the next look follows at once."""
        cfg = self.config
        started = time.time()
        previewed = self._cursor
        while True:
            self.check_stop()
            n_new, top = self.usable_labels_after(self._cursor)
            waited = time.time() - started
            if n_new >= n or (waited >= cfg.label_timeout_s and n_new >= cfg.min_labels):
                self.progress.put_metrics(r - 1, {M.seconds("wait"): waited})
                return top
            # Shown capped at the round's target: labels past it count towards the next round.
            shown = min(n_new, n)

            def share(done: int = n_new) -> float | None:
                return min(1.0, done / max(1, n))

            self.progress.set_phase(f"round {r}: waiting for labels ({shown}/{n} usable)", share)
            self.top_up()
            if preview is not None and n_new and top > previewed:
                self._preview(r, preview, top, n_new)
                previewed = top
                continue
            self.stop_event.wait(cfg.poll_seconds)

    def _preview(self, r: int, preview: Preview, top: int, n_new: int) -> None:
        """The live fit on the labels up to ``top``: its validation accuracy goes to the
        dashboard, its time to the label → model latency."""
        with self.progress.timed(r - 1, "reward_preview"):
            fit = preview(self._answers(self._cursor, top))
        self._fits.append((top, utcnow()))
        if fit is not None:
            self.progress.put_metrics(r - 1, {M.PREVIEW_LABELS: n_new, M.PREVIEW_VAL_ACC: fit.val_acc})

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
        with self.pairs.lock:
            n_new, open_now = self._usable_and_open(self._cursor)
            missing = self._pairs_for(n - n_new) - open_now
            if missing <= 0:
                return 0
            from trainer.reward_model import RewardModel

            model_dir = self.files.policy_dir(p) / "reward_model"
            model = RewardModel.load(model_dir) if (model_dir / "reward_model.json").exists() else None
            added = self.pairs.publish_pairs(p, round_id, clip_ids, segments, missing, model)
        if added:
            log.info("[%s] topped the queue up with %d pairs", self.name, added)
        return added

    def _answers(self, cursor: int, upto: int) -> list[Answer]:
        """Every label with cursor < id ≤ upto, oldest first, as the loop's answers (a
        label on a clip without a segment file, inserted by hand, cannot be trained on)."""
        with self.db.read_session() as s:
            rows = s.execute(
                select(Label.left_clip_id, Label.right_clip_id, Label.choice, Label.labeller_id, Label.strength)
                .where(Label.experiment_id == self.experiment_id, Label.id > cursor, Label.id <= upto)
                .order_by(Label.id)
            ).all()
            clip_ids = {c for row in rows for c in row[:2]}
            paths = dict(s.execute(select(Clip.id, Clip.segment_path).where(Clip.id.in_(clip_ids))).all())
        base = self.files.root / "segments"
        names: dict[int, str] = {}
        for cid, rel in paths.items():
            if rel and (self.files.data_dir / rel).is_file() and (self.files.data_dir / rel).is_relative_to(base):
                names[cid] = str((self.files.data_dir / rel).relative_to(base))
        return [
            Answer(names[a], names[b], choice, labeller_id=who, strength=strength)
            for a, b, choice, who, strength in rows
            if a in names and b in names
        ]

    def labeller_weights(self) -> dict[int, float]:
        """Each labeller's weight in the reward fit now (app/quality.py: reliability from
        gold answers and agreement; 0 for a flagged labeller under ``drop_flagged_labellers``)."""
        with self.db.read_session() as s:
            found = labeller_weights(s, self.experiment_id, self.config)
        return {lid: weight for lid, (weight, _flagged) in found.items()}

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
        used = [(i, t, next(at for top, at in fits if top >= i)) for i, t in landed]
        waits = [(at - t).total_seconds() for _, t, at in used]
        self._append_latency(r + 1, used)  # r is the policy whose clips round r + 1 labelled
        if waits:
            self.progress.put_metrics(
                r,
                {
                    "label_to_model_mean_s": float(np.mean(waits)),
                    "label_to_model_p90_s": float(np.percentile(waits, 90)),
                    "label_to_model_max_s": float(np.max(waits)),
                },
            )

    def _append_latency(self, r: int, used: list[tuple[int, datetime, datetime]]) -> None:
        """Add round r's labels to the run's ``label_latency.csv`` (one row per label)."""
        if not used:
            return
        path = self.files.root / LABEL_LATENCY_FILE
        new = not path.exists()
        with path.open("a", newline="") as f:
            out = csv.writer(f)
            if new:
                out.writerow(["round", "label_id", "landed_at", "used_at", "wait_s"])
            for i, landed, at in used:
                out.writerow([r, i, landed.isoformat(), at.isoformat(), f"{(at - landed).total_seconds():.3f}"])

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
            query = select(
                self._usable_query(cursor).scalar_subquery(), self.pairs.open_pairs_query().scalar_subquery()
            )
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
