"""Cohen's kappa and Krippendorff's alpha (app/interrater.py) against values worked out by hand."""

from __future__ import annotations

import pytest

from app.interrater import cohen_kappa, krippendorff_alpha


def test_kappa_two_categories_by_hand():
    # 10 items: both say a on 4, both b on 3, x=a/y=b once, x=b/y=a twice.
    # p_o = 7/10; x: 5 a, 5 b; y: 6 a, 4 b; p_e = (5*6 + 5*4)/100 = 0.5;
    # kappa = (0.7 - 0.5) / (1 - 0.5) = 0.4.
    pairs = [("a", "a")] * 4 + [("b", "b")] * 3 + [("a", "b")] + [("b", "a")] * 2
    assert cohen_kappa(pairs) == pytest.approx(0.4)


def test_kappa_three_categories_by_hand():
    # p_o = 6/10; x: a 4, b 3, e 3; y: a 5, b 3, e 2; p_e = (20 + 9 + 6)/100 = 0.35;
    # kappa = 0.25 / 0.65 = 5/13.
    pairs = [("a", "a")] * 3 + [("b", "b")] * 2 + [("e", "e"), ("a", "b"), ("b", "e")] + [("e", "a")] * 2
    assert cohen_kappa(pairs) == pytest.approx(5 / 13)


def test_kappa_extremes_and_undefined():
    assert cohen_kappa([("a", "a"), ("b", "b"), ("a", "a")]) == pytest.approx(1.0)
    # Always opposite, each side half the time: p_o = 0, p_e = 0.5 -> -1.
    assert cohen_kappa([("a", "b")] * 5 + [("b", "a")] * 5) == pytest.approx(-1.0)
    assert cohen_kappa([]) is None
    assert cohen_kappa([("a", "a")] * 6) is None  # p_e = 1: one category only, nothing to measure


def test_alpha_small_example_by_hand():
    # Units [a,a], [a,b], [b,b], [b,b,a] (and [a], which pairs with nothing).
    # Disagreeing ordered pairs / (m - 1): 0 + 2 + 0 + 4/2 = 4. n_a = 4, n_b = 5, n = 9.
    # Expected: n^2 - (16 + 25) = 40. alpha = 1 - (9 - 1) * 4 / 40 = 0.2.
    units = [["a", "a"], ["a", "b"], ["b", "b"], ["b", "b", "a"], ["a"]]
    assert krippendorff_alpha(units) == pytest.approx(0.2)


def test_alpha_krippendorff_published_example():
    # Krippendorff (2011), "Computing Krippendorff's Alpha-Reliability": 4 observers,
    # 12 units, nominal values with gaps; the paper's nominal alpha is 0.743.
    n = None
    rows = [
        [1, 2, 3, 3, 2, 1, 4, 1, 2, n, n, n],
        [1, 2, 3, 3, 2, 2, 4, 1, 2, 5, n, 3],
        [n, 3, 3, 3, 2, 3, 4, 2, 2, 5, 1, n],
        [1, 2, 3, 3, 2, 4, 4, 1, 2, 5, 1, n],
    ]
    units = [[v for v in unit if v is not None] for unit in zip(*rows)]
    assert krippendorff_alpha(units) == pytest.approx(0.743, abs=5e-4)


def test_alpha_perfect_and_undefined():
    assert krippendorff_alpha([["a", "a"], ["b", "b", "b"]]) == pytest.approx(1.0)
    assert krippendorff_alpha([["a"], ["b"]]) is None  # nothing pairable
    assert krippendorff_alpha([["a", "a"], ["a", "a"]]) is None  # one value only: no disagreement possible
    assert krippendorff_alpha([]) is None
