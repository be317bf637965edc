"""The segments a round labels: rolled from the current policy (how many: enough for
the candidate pairs), and the automatic (demo window, policy window) pairs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.types import Demos, Segment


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


def demo_comparisons(
    demos: Demos, segments: Sequence[Segment], n: int, rng: np.random.Generator
) -> tuple[list[Segment], list[tuple[int, int]]]:
    """``n`` (demo window, policy window) pairs of equal length, the demo first.

    The length is the shorter of the demo episodes (windows) and the policy segments;
    each pair takes a random window of a random demo episode and of a random segment.
    Returns the segments (demo windows, then policy windows) and the index pairs.
    """
    spans = [s for s in demos.episodes() if s.stop > s.start]
    length = min(min(s.stop - s.start for s in spans), min(seg.n_steps for seg in segments))
    env_id = segments[0].env_id
    demo_segs: list[Segment] = []
    policy_segs: list[Segment] = []
    for _ in range(n):
        span = spans[int(rng.integers(len(spans)))]
        start = span.start + int(rng.integers(span.stop - span.start - length + 1))
        window = slice(start, start + length)
        demo_segs.append(
            Segment(
                obs=demos.obs[window],
                actions=demos.actions[window],
                true_rewards=np.nan_to_num(demos.rewards[window]),
                qpos=np.zeros((length, 0)),
                qvel=np.zeros((length, 0)),
                env_id=env_id,
                meta={"source": "demo", "start": int(start)},
            )
        )
        seg = segments[int(rng.integers(len(segments)))]
        k = int(rng.integers(seg.n_steps - length + 1))
        policy_segs.append(
            Segment(
                obs=seg.obs[k : k + length],
                actions=seg.actions[k : k + length],
                true_rewards=seg.true_rewards[k : k + length],
                qpos=seg.qpos[k : k + length],
                qvel=seg.qvel[k : k + length],
                env_id=env_id,
                meta=dict(seg.meta, source="policy-window", window_start=k),
            )
        )
    return demo_segs + policy_segs, [(i, n + i) for i in range(n)]
