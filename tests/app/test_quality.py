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
    # Gold-only reliabilities (Beta(4, 1) + gold answers): ann 6/7, bob 5/7, cat 4/5 (none).
    # ann: gold 2 of 2. Couples: G1 (bob: b) 0/1, G2 (bob: b) 1/1, P1 (bob b, cat a) 1/2 -> 2/4.
    # P1's truth by the others: a ∝ (1/7)(4/5) = 8/70, b ∝ (5/7)(1/10) = 5/70, equal ∝ (1/7)(1/10) = 1/70;
    # ann's a scores (8 + 0.5·1)/14 = 17/28. Reliability (4 + 2 + 17/28) / (5 + 2 + 1) = 185/224.
    assert (ann.name, ann.labels, ann.answered, ann.gold_answered, ann.gold_correct) == ("ann", 3, 3, 2, 2)
    assert ann.gold_accuracy == 1.0 and ann.shared_pairs == 3 and ann.agreement == pytest.approx(0.5)
    assert ann.reliability == pytest.approx(185 / 224) and ann.median_response_ms == 2000.0
    # bob: gold 1 of 2; couples G1 0/1, G2 1/1, P1 0/2 -> 1/4. P1 by ann (a, 6/7) and cat (a, 4/5):
    # a ∝ 96/140, b ∝ 1/140, equal ∝ 1/140; bob's b scores (1 + 0.5)/98 = 3/196.
    # Reliability (4 + 1 + 3/196) / 8 = 983/1568.
    assert (bob.labels, bob.answered, bob.gold_answered, bob.gold_correct, bob.gold_accuracy) == (4, 3, 2, 1, 0.5)
    assert bob.agreement == pytest.approx(0.25) and bob.reliability == pytest.approx(983 / 1568)
    assert bob.skip_share == 0.25 and bob.cant_tell_share == 0.0 and bob.median_response_ms is None
    # cat: no gold answer (a cant_tell is not one); P1 with ann (a) and bob (b): agreement 1/2.
    # P1 by ann (a, 6/7) and bob (b, 5/7): a ∝ 12/98, b ∝ 5/98, equal ∝ 1/98; cat's a scores 12.5/18.
    # Reliability (4 + 25/36) / 6 = 169/216.
    assert (cat.gold_answered, cat.gold_accuracy, cat.shared_pairs) == (0, None, 1)
    assert cat.agreement == pytest.approx(0.5) and cat.reliability == pytest.approx(169 / 216)
    assert cat.cant_tell_share == 0.5
    assert not any(r.flagged for r in q.labellers)  # too little evidence for anyone (bob is at 0.63)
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
    assert "below 0.63 over 10 gold answers (0 right)" in (flipper.flag_reason or "")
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


def test_agreeing_with_a_backwards_labeller_counts_against_you_and_disagreeing_with_one_for_you():
    """G answers 10 gold pairs right, F (the flipper) all 10 wrong. M shares 6 pairs with F
    only and answers them rightly, so never agrees with F; K shares 6 others with F and
    always agrees with F. N shares 12 pairs with G and agrees; B disagrees with G and N."""
    gold = {g: ("clip_a" if g % 2 else "clip_b") for g in range(1, 11)}
    flip = {"clip_a": "clip_b", "clip_b": "clip_a"}
    G, F, M, K, N, B = 1, 2, 3, 4, 5, 6
    answers = [Answer(G, g, "left", gold[g], None, gold[g]) for g in gold]
    answers += [Answer(F, g, "left", flip[gold[g]], None, gold[g]) for g in gold]

    def pairs(first: int) -> dict[int, str]:
        return {p: ("clip_a" if p % 3 else "clip_b") for p in range(first, first + 6)}

    for p, t in pairs(200).items():
        answers += [Answer(F, p, "left", flip[t], None, None), Answer(M, p, "left", t, None, None)]
    for p, t in pairs(300).items():
        answers += [Answer(F, p, "left", flip[t], None, None), Answer(K, p, "left", flip[t], None, None)]
    for p, t in {**pairs(100), **pairs(106)}.items():
        answers += [Answer(G, p, "left", t, None, None), Answer(N, p, "left", t, None, None)]
    for p, t in pairs(106).items():
        answers.append(Answer(B, p, "left", flip[t], None, None))
    q = {r.labeller_id: r for r in assess(answers, {}).labellers}
    assert q[F].flagged and q[F].reliability < 0.4
    # F's answer (gold-only reliability 4/15, below a third) points away from itself: M, who never agreed
    # with F, is trusted more than K, who always did.
    assert q[M].agreement == 0.0 and q[K].agreement == 1.0
    # Per pair M scores 0.367 + 0.5·0.367 = 0.55, K 0.267 + 0.5·0.367 = 0.45 (F's truth: its own
    # answer 0.267, the other clip and equal 0.367 each): (4 + 6·0.55)/11 against (4 + 6·0.45)/11.
    assert q[M].reliability == pytest.approx((4 + 6 * 0.55) / 11, abs=1e-3)
    assert q[K].reliability == pytest.approx((4 + 6 * 0.45) / 11, abs=1e-3)
    # Agreeing with a trusted labeller counts nearly in full; disagreeing with two, nearly nothing.
    assert q[N].reliability > 0.8 and not q[N].flagged
    assert q[B].reliability < 0.4 and not q[B].flagged  # 6 shared pairs: too little evidence to flag
