"""The segments a round labels: rolled from the current policy, and how many (enough for
the candidate pairs)."""

from __future__ import annotations

import math
from typing import Any

from app.contract.settings import LearningSettings
from trainer.types import Segment


def make_round_segments(
    bundle: Any,
    env_id: str,
    n_segments: int,
    *,
    seed: int,
    round_index: int,
    checkpoint: str | None = None,
    skip_fallen: bool = False,
    seconds: float | None = None,
) -> list[Segment]:
    """Roll the bundle's current policy (sampled actions) and cut 1.5 s segments
    (``skip_fallen``: none that starts after a fall; ``trainer.rollout.collect_segments``)."""
    from trainer.envs import segment_steps
    from trainer.rollout import collect_segments

    return collect_segments(
        bundle.model,
        env_id,
        n_segments,
        seed=seed,
        obs_normalizer=bundle.vecnorm,
        deterministic=False,
        seg_len=segment_steps(env_id, seconds) if seconds is not None else None,
        horizon=bundle.config.horizon,
        meta={"round": round_index, "checkpoint": checkpoint},
        skip_fallen=skip_fallen,
    )


def segments_per_round(config: LearningSettings, pairs_per_round: int) -> int:
    """Enough segments that 10× candidate pairs exist, and at least 20."""
    if config.segments_per_round > 0:
        return config.segments_per_round
    need = math.ceil((1 + math.sqrt(1 + 8 * config.candidates_factor * pairs_per_round)) / 2) + 1
    return max(20, need)
