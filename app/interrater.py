"""Agreement between labellers beyond chance: Cohen's kappa and Krippendorff's alpha.

Small, exact and dependency-free; ``app/quality.py`` feeds them the labellers' answers
(a category per answer: which clip of the pair is better, or equal). Both return None
where the statistic is undefined (nothing to compare, or no variation to agree on).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Hashable, Iterable, Sequence


def cohen_kappa(pairs: Sequence[tuple[Hashable, Hashable]]) -> float | None:
    """Cohen's kappa of two raters from their answers on the same items, ``(x, y)`` each.

    kappa = (p_o - p_e) / (1 - p_e): p_o is the share of items they agree on, p_e the
    agreement expected by chance from each rater's own distribution of categories,
    sum over c of (share of x answers that are c) * (share of y answers that are c).
    1 is perfect agreement, 0 no better than chance, below 0 worse than chance.
    None for no items, or when chance alone agrees fully (p_e = 1: both raters gave one
    and the same category to every item, so agreement says nothing).
    """
    n = len(pairs)
    if n == 0:
        return None
    observed = sum(x == y for x, y in pairs) / n
    xs = Counter(x for x, _ in pairs)
    ys = Counter(y for _, y in pairs)
    expected = sum(xs[c] * ys[c] for c in xs) / (n * n)
    if expected >= 1.0:
        return None
    return (observed - expected) / (1.0 - expected)


def krippendorff_alpha(units: Iterable[Sequence[Hashable]]) -> float | None:
    """Krippendorff's alpha for nominal data, any number of raters, missing answers allowed.

    ``units``: for each item, the values the raters who answered it gave (one per rater;
    items with fewer than two values cannot be paired and are left out). With the
    coincidence matrix o[c][k] = sum over items of (ordered pairs of answers (c, k) from
    different raters) / (m - 1), m the item's answers, n_c = sum_k o[c][k] and
    n = sum_c n_c:

        alpha = 1 - (n - 1) * sum_{c != k} o[c][k] / sum_{c != k} n_c * n_k

    i.e. 1 - observed disagreement / disagreement expected by chance. 1: perfect
    agreement, 0: chance. None when no item has two answers, or every answer has the same
    value (no disagreement is possible, so none is expected).
    """
    disagree = 0.0  # sum over c != k of o[c][k]
    totals: Counter[Hashable] = Counter()  # n_c
    for values in units:
        m = len(values)
        if m < 2:
            continue
        counts = Counter(values)
        # Ordered pairs (i, j), i != j, within the item: those with different values.
        differing = m * m - sum(v * v for v in counts.values())
        disagree += differing / (m - 1)
        totals.update(counts)  # each value is in m - 1 pairs of weight 1 / (m - 1)
    n = sum(totals.values())
    if n < 2:
        return None
    expected = n * n - sum(v * v for v in totals.values())  # sum over c != k of n_c * n_k
    if expected == 0:
        return None
    return 1.0 - (n - 1) * disagree / expected
