"""Numbers over seeds: a CSV field as a number, means and spreads that skip the missing,
and the 95 % interval of a mean."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np


def to_float(value: Any) -> float | None:
    """``value`` as a float; None for an empty, unreadable or NaN field."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(out) else out


def mean_of(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def std_of(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.std(vals)) if vals else None


# Student's t, two-sided 95 %, by degrees of freedom (n seeds − 1); beyond 10, 30 and 60
# the next row down is used, which only widens the interval.
_T95 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    30: 2.042,
    60: 2.000,
}


def mean_interval(mean: float | None, pop_std: float | None, n: int) -> tuple[float, float] | None:
    """The 95 % interval of a mean over ``n`` seeds (t-based), from the population std the
    summary keeps; None for fewer than 2 seeds."""
    if mean is None or pop_std is None or n < 2:
        return None
    df = n - 1
    t = _T95[max(k for k in _T95 if k <= df)]
    # t × sample std / √n, and the sample std is pop_std × √(n / df): t × pop_std / √df.
    half = t * pop_std / df**0.5
    return mean - half, mean + half
