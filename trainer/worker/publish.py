"""A policy's clips: its segments saved once, rendered to browser-playable MP4s and
inserted as clip rows under the policy's round row (a restarted round finds them all by
key and renders only what is missing)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy import select

from app.contract.settings import LearningSettings
from app.db import Database
from app.models import Clip, Round, utcnow
from trainer.types import Segment
from trainer.worker.paths import ExperimentFiles, atomic_dir
from trainer.worker.progress import Progress


class ClipPublisher:
    """Policy p's clips (labelled in round p + 1) and the round rows they hang from."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        env_id: str,
        config: LearningSettings,
        files: ExperimentFiles,
        progress: Progress,
        check_stop: Callable[[], None],
    ) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.env_id = env_id
        self.config = config
        self.files = files
        self.progress = progress
        self.check_stop = check_stop
        self._renderer: Any = None

    def round_row(self, r: int, checkpoint: Path | None = None, status: str | None = None) -> int:
        with self.db.session() as s:
            row = s.scalar(select(Round).where(Round.experiment_id == self.experiment_id, Round.index == r))
            if row is None:
                row = Round(experiment_id=self.experiment_id, index=r)
                s.add(row)
            if checkpoint is not None:
                row.checkpoint_path = str(checkpoint.relative_to(self.files.data_dir))
            if status is not None:
                row.status = status
                if status == "done":
                    row.finished_at = utcnow()
            s.flush()
            return row.id

    def save_segments(self, p: int, rolled: list[Segment]) -> list[Segment]:
        """Policy p's segments, saved once (a restarted round reuses the saved ones: its
        clips show them)."""
        seg_dir = self.files.segments_dir(p)
        if not seg_dir.exists():

            def build(tmp: Path) -> None:
                tmp.mkdir(parents=True)
                for i, seg in enumerate(rolled):
                    seg.save(tmp / f"r{p:03d}_{i:03d}.npz")

            atomic_dir(seg_dir, build)
        return [Segment.load(f) for f in sorted(seg_dir.glob("*.npz"))]

    def publish_clips(self, p: int, segments: list[Segment]) -> tuple[list[int], int]:
        """Render policy p's clips (those not rendered yet) and insert their rows."""
        files = sorted(self.files.segments_dir(p).glob("*.npz"))
        renderer = self._renderer_for()
        done = [0]
        self.progress.set_phase(f"round {p + 1}: rendering {len(files)} clips", lambda: done[0] / max(1, len(files)))
        with self.progress.timed(p, "render"):
            for i, seg in enumerate(segments):
                out = self.files.data_dir / self.files.clip_rel(p, i)
                if not out.exists():
                    out.parent.mkdir(parents=True, exist_ok=True)
                    renderer.render_segment(seg, out, fps=self.config.clip_fps)
                done[0] = i + 1
                self.check_stop()
        with self.progress.timed(p, "database"):
            round_id = self.round_row(p, checkpoint=self.files.policy_dir(p))
            clip_ids = self.insert_clips(p, round_id, files, segments)
        return clip_ids, round_id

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
                    video_path=self.files.clip_rel(r, i),
                    segment_path=str(path.relative_to(self.files.data_dir)),
                    n_steps=seg.n_steps,
                    fps=self.config.clip_fps,
                    true_return=seg.true_return,
                    info={"round": r, "checkpoint": f"round_{r:03d}", "start": seg.meta.get("start")},
                )
                s.add(clip)
                s.flush()
                have[keys[i]] = clip.id
        return [have[k] for k in keys]

    def _renderer_for(self) -> Any:
        if self._renderer is None:
            from trainer.render import Renderer

            self._renderer = Renderer(self.env_id, width=self.config.clip_width, height=self.config.clip_height)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
