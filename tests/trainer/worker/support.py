"""What the worker's publish stage does after rendering, for the worker tests: the round
row, the clip rows for ``segments`` (saved as segment files), then up to ``pairs`` pairs,
uniform (no reward model to rank them by)."""

from __future__ import annotations

from trainer.types import Segment
from trainer.worker import ExperimentWorker


def publish_segments(
    worker: ExperimentWorker, r: int, segments: list[Segment], pairs: int
) -> tuple[int, list[int], int]:
    """Publish round ``r`` of ``segments``; returns (round id, clip ids, pairs added)."""
    seg_dir = worker.files.segments_dir(r)
    seg_dir.mkdir(parents=True, exist_ok=True)
    files = [seg.save(seg_dir / f"r{r:03d}_{i:03d}.npz") for i, seg in enumerate(segments)]
    round_id = worker.clips.round_row(r)
    clip_ids = worker.clips.insert_clips(r, round_id, files, segments)
    added = worker.pairs.publish_pairs(r, round_id, clip_ids, segments, pairs, model=None)
    return round_id, clip_ids, added
