"""How a run's label budget splits over its rounds: the one rule the worker and
``preflab run`` follow (``LearningSettings.round_labels``)."""

from __future__ import annotations

FIRST_ROUND_MOST_SHARE = 0.25
"""The most of a run's labels that ``first_round_min_labels`` takes for round 1: the
share the grid measured (25 of 100 labels)."""


def labels_schedule(total: int, rounds: int, first_share: float = 0.0) -> list[int]:
    """Labels per round 1..R: even split, the remainder to the earliest rounds.

    With ``first_share`` > 0, round 1 gets that share of ``total`` (rounded, and never
    less than an even split would give it) and the later rounds split the rest evenly."""
    base, extra = divmod(total, rounds)
    even = [base + (1 if r < extra else 0) for r in range(rounds)]
    if first_share <= 0 or rounds == 1:
        return even
    first = max(even[0], round(total * first_share))
    return [first] + labels_schedule(total - first, rounds - 1)


def first_round_share_fits(total: int, rounds: int, first_share: float) -> bool:
    """Whether asking for ``first_share`` of ``total`` labels in round 1 still leaves every
    later round at least one label."""
    if first_share <= 0 or rounds <= 1:
        return True
    return total - labels_schedule(total, rounds, first_share)[0] >= rounds - 1


def first_round_share_for(least: int, labels: int, rounds: int) -> float:
    """The share of ``labels`` that gives round 1 at least ``least`` labels: 0 (an even
    split) where the split already gives round 1 that many. Never more than a quarter of
    the labels, nor so many that a later round goes without."""
    if rounds <= 1 or least <= 0:
        return 0.0
    first = min(least, round(labels * FIRST_ROUND_MOST_SHARE), labels - (rounds - 1))
    if first <= labels_schedule(labels, rounds)[0]:
        return 0.0
    return first / labels
