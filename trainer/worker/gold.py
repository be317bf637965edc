"""Gold pairs the worker makes itself (``auto_gold_share``): pairs whose answer is not in
doubt, added to a round's pairs so that labellers can be scored without an operator.

The rule: a clip in which the agent stays up throughout (the true env would not have
ended the episode anywhere in it) against one in which it falls in the first half of the
clip (``Segment.meta["fell_at"]`` before the middle step, written by
``trainer.rollout``). The upright clip is the known answer. It uses only the env's own
fall signal (the termination the training env switches off), never the true reward, so
it holds for a task whose reward cannot be written down. A fall late in a clip is left
out: a clip that hops fast and falls near its end can earn more than one that stands
still (``benchmarks/bench_auto_gold.py`` measures how often the known answer agrees with
the true return, both ways).

Everything else about gold pairs (queues, scoring, never retiring) is app/gold.py's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from trainer.types import Segment


def upright(seg: Segment) -> bool:
    """The agent stays up for the whole clip."""
    return seg.meta.get("fell_at") is None


def falls_early(seg: Segment) -> bool:
    """The agent falls (or lies fallen) before the clip's middle step."""
    fell_at = seg.meta.get("fell_at")
    return fell_at is not None and int(fell_at) < seg.n_steps // 2


def fall_gold_pairs(
    segments: Sequence[Segment],
    n: int,
    rng: np.random.Generator,
    exclude: set[tuple[int, int]] | frozenset[tuple[int, int]] = frozenset(),
) -> list[tuple[int, int, int]]:
    """Up to ``n`` pairs ``(i, j, better)`` of segment indices, drawn uniformly among the
    (upright, falls early) pairs not in ``exclude`` (either order), each segment in at
    most one of them; ``better`` is the upright one's index. The upright clip is shown on
    either side at random (``i`` is not always the better)."""
    if n <= 0:
        return []
    ups = [i for i, s in enumerate(segments) if upright(s)]
    downs = [i for i, s in enumerate(segments) if falls_early(s)]
    if not ups or not downs:
        return []
    candidates = [(u, d) for u in ups for d in downs if (u, d) not in exclude and (d, u) not in exclude]
    chosen: list[tuple[int, int, int]] = []
    used: set[int] = set()
    for k in rng.permutation(len(candidates)):
        u, d = candidates[int(k)]
        if u in used or d in used:
            continue
        used.update((u, d))
        chosen.append((u, d, u) if rng.random() < 0.5 else (d, u, u))
        if len(chosen) == n:
            break
    return chosen
