"""Per-labeller quality (app/quality.py) from hand-built answers, checked against hand-worked numbers."""

from __future__ import annotations

import pytest

from app.quality import Answer, assess, outcome

G1, G2, P1, P2 = 1, 2, 3, 4  # G1's known answer: clip_a; G2's: clip_b; P1, P2 ordinary


def ans(who: int, pair: int, choice: str, picked: str | None = None, ms: int | None = None) -> Answer:
    gold = {G1: "clip_a", G2: "clip_b"}.get(pair)
    return Answer(who, pair, choice, picked, ms, gold)


def test_outcome_is_against_the_pairs_own_clips_whatever_side_was_shown():
    assert outcome("left", 10, 11, clip_a_id=10) == "clip_a"
    assert outcome("left", 11, 10, clip_a_id=10) == "clip_b"
    assert outcome("right", 11, 10, clip_a_id=10) == "clip_a"
    assert outcome("equal", 11, 10, clip_a_id=10) == "equal"
    assert outcome("cant_tell", 11, 10, clip_a_id=10) is None and outcome("skip", 10, 11, clip_a_id=10) is None


def test_three_labellers_by_hand():
    answers = [
        ans(1, G1, "left", "clip_a", 1000), ans(1, G2, "right", "clip_b", 3000), ans(1, P1, "left", "clip_a"),
        ans(2, G1, "right", "clip_b"), ans(2, G2, "left", "clip_b"), ans(2, P1, "left", "clip_b"), ans(2, P2, "skip"),
        ans(3, P1, "right", "clip_a"), ans(3, G1, "cant_tell"),
    ]
    q = assess(answers, {1: "ann", 2: "bob", 3: "cat"})
    ann, bob, cat = q.labellers
    # ann: gold 2 of 2. Couples: G1 (bob: b) 0/1, G2 (bob: b) 1/1, P1 (bob b, cat a) 1/2 -> 2/4.
    # Reliability: right = 2 + 0.5 * 1/2, trials = 2 + 0.5 -> (4 + 2.25) / (5 + 2.5).
    assert (ann.name, ann.labels, ann.answered, ann.gold_answered, ann.gold_correct) == ("ann", 3, 3, 2, 2)
    assert ann.gold_accuracy == 1.0 and ann.shared_pairs == 3 and ann.agreement == pytest.approx(0.5)
    assert ann.reliability == pytest.approx(6.25 / 7.5) and ann.median_response_ms == 2000.0
    # bob: gold 1 of 2; couples G1 0/1, G2 1/1, P1 0/2 -> 1/4; reliability (4 + 1 + 0) / (5 + 2 + 0.5).
    assert (bob.labels, bob.answered, bob.gold_answered, bob.gold_correct, bob.gold_accuracy) == (4, 3, 2, 1, 0.5)
    assert bob.agreement == pytest.approx(0.25) and bob.reliability == pytest.approx(5 / 7.5)
    assert bob.skip_share == 0.25 and bob.cant_tell_share == 0.0 and bob.median_response_ms is None
    # cat: no gold answer (a cant_tell is not one); P1 with ann (a) and bob (b): 1/2.
    assert (cat.gold_answered, cat.gold_accuracy, cat.shared_pairs) == (0, None, 1)
    assert cat.agreement == pytest.approx(0.5) and cat.reliability == pytest.approx(4.25 / 5.5)
    assert cat.cant_tell_share == 0.5
    assert not any(r.flagged for r in q.labellers)  # too little evidence for anyone
    # Alpha over G1 [a, b], G2 [b, b], P1 [a, b, a]: disagreement 2 + 0 + 4/2 = 4; n_a 3, n_b 4,
    # n 7; expected 49 - 25 = 24; alpha = 1 - 6 * 4 / 24 = 0.
    assert q.alpha_pairs == 3 and q.alpha == pytest.approx(0.0)
    assert q.kappas == [] and ann.kappa_mean is None  # nobody shares 10 pairs


def test_flag_needs_enough_evidence_and_a_low_reliability():
    gold = {g: ("clip_a" if g % 2 else "clip_b") for g in range(1, 11)}
    flip = {"clip_a": "clip_b", "clip_b": "clip_a"}

    def on(who: int, pairs: range, wrong: bool) -> list[Answer]:
        return [Answer(who, g, "left", flip[gold[g]] if wrong else gold[g], None, gold[g]) for g in pairs]

    q = assess(on(1, range(1, 11), False) + on(2, range(1, 11), True) + on(3, range(1, 10), True), {})
    good, flipper, short = q.labellers
    # Gold alone, no ordinary pairs: the good one 10/10, the flipper 0/10 -> 4/15, the short one 0/9.
    assert good.reliability == pytest.approx(14 / 15) and not good.flagged and good.flag_reason is None
    assert flipper.reliability == pytest.approx(4 / 15) and flipper.flagged
    assert "below 0.6 over 10 gold answers (0 right)" in (flipper.flag_reason or "")
    assert short.reliability == pytest.approx(4 / 14) and not short.flagged  # 9 answers: not enough yet
    # Good and flipper share 10 pairs, always opposite, half clip_a: kappa -1. The short
    # one shares 9 with each: no kappa.
    assert [(k.labeller_a_id, k.labeller_b_id, k.shared) for k in q.kappas] == [(1, 2, 10)]
    assert q.kappas[0].kappa == pytest.approx(-1.0) and good.kappa_mean == pytest.approx(-1.0)
    assert short.kappa_mean is None


def test_label_weight_is_the_margin_over_a_coin_relative_to_a_new_labeller():
    from app.quality import PRIOR_MEAN, label_weight

    assert label_weight(PRIOR_MEAN, False) == pytest.approx(1.0)  # a new labeller: the prior's mean
    assert label_weight(0.9, False) == pytest.approx(0.8 / 0.6)
    assert label_weight(0.5, False) == 0.0 and label_weight(0.2, False) == 0.0  # chance or worse
    # A flagged labeller weighs 0 while flagged labellers are left out; else as their reliability says.
    assert label_weight(0.55, True) == 0.0
    assert label_weight(0.55, True, drop_flagged=False) == pytest.approx(0.1 / 0.6)
    # Weighting off: every labeller 1, but a flagged one still left out unless that is off too.
    assert label_weight(0.55, False, weighted=False) == 1.0 and label_weight(0.55, True, weighted=False) == 0.0
    assert label_weight(0.55, True, weighted=False, drop_flagged=False) == 1.0
