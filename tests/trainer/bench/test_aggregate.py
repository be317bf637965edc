"""The cells' metrics summarised (``trainer.bench.aggregate``): the normalised return and
each seed's statistics."""

from __future__ import annotations

import pytest

from trainer.bench.aggregate import _seed_stats
from trainer.loop.evaluation import normalized_return


def test_normalised_return_is_zero_for_random_and_one_for_the_expert():
    assert normalized_return(10.0, 110.0, 10.0) == 0.0
    assert normalized_return(110.0, 110.0, 10.0) == 1.0
    assert normalized_return(60.0, 110.0, 10.0) == pytest.approx(0.5)
    assert normalized_return(60.0, None, 10.0) == ""


def test_the_late_rounds_mean_shows_a_seed_that_collapsed_only_in_its_last_round():
    """The summary's "late" figure is each seed's mean over the last half of its rounds:
    a run at the expert's level for rounds 3-9 that fell in round 10 reads 0.84 there
    (and 0.2 as its final), one that never got there reads low on both."""

    def rows(norms):
        return [{"round": r, "normalized_return": n, "true_return_mean": 100 + 1000 * n, "labels": 50 * r,
                 "return_corr": "", "wall_time_s": 1.0} for r, n in enumerate(norms)]  # fmt: skip

    collapsed = _seed_stats(rows([0.1, 0.5, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2]))
    assert collapsed["final"] == 0.2 and collapsed["late"] == pytest.approx(0.84)
    slow = _seed_stats(rows([0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]))
    assert slow["late"] == pytest.approx(0.4)
