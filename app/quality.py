"""How well each labeller of an experiment labels: gold accuracy, agreement, reliability, flags.

An *answer* here is a label that states a preference, resolved to the pair's own clips:
``clip_a`` or ``clip_b`` (the better one, whichever side it was shown on) or ``equal``.
``cant_tell`` and ``skip`` are labels but not answers. Per labeller:

- ``labels``: every label (skips included); ``answered``: the answers among them;
  ``skip_share``, ``cant_tell_share``: shares of ``labels``.
- ``gold_answered``, ``gold_correct``, ``gold_accuracy``: answers on gold pairs
  (app/gold.py), and the share that match the known answer.
- ``shared_pairs``: pairs the labeller answered that someone else answered too;
  ``agreement``: of all (their answer, another's answer) couples on those pairs, the
  share that are the same. ``kappa_mean``: the mean of their Cohen's kappas with each
  labeller they share at least ``MIN_SHARED_FOR_KAPPA`` pairs with.
- ``median_response_ms``: the median time to answer the page reported (``response_ms``).
- ``reliability``: the estimated chance that their answer is right, the mean of a
  Beta posterior: a Beta(``PRIOR_RIGHT``, ``PRIOR_WRONG``) prior (mean 0.8, as much
  weight as 5 answers: a new labeller is trusted as a typical one), then each answer on a
  gold pair or a shared ordinary pair counts as one answer, right by its ``score``
  against the truth (1 the same, 0.5 where one of the two is ``equal``, as an equal label
  is a 0.5 target in the fit, 0 the opposite). On a gold pair the truth is the known
  answer. On a shared ordinary pair it is not known: the answer is right in its expected
  score under the truth the *others'* answers point to, each of theirs trusted by their
  gold-only reliability (the same Beta, from gold answers alone): a one-coin model in
  which a labeller of reliability r gives the true outcome with probability r and each
  of the other two with (1 − r)/2, the three outcomes equally likely beforehand. So
  agreeing with a trusted labeller counts nearly in full, agreeing with a careless one
  little, and disagreeing with one who answers backwards counts for you. Gold pairs count
  only by their known answer, not again by agreement.
- ``flagged``: ``reliability`` below ``FLAG_BELOW`` once the labeller has at least
  ``MIN_EVIDENCE`` gold answers and shared ordinary pairs together.

The reward fit weighs each label by its labeller's ``label_weight``: ``2·reliability − 1``
(how far their answers beat a coin) over a new labeller's (``2·0.8 − 1``), so a new
labeller's labels weigh 1, a labeller at chance or worse 0; a flagged labeller's weigh 0
where the experiment leaves flagged labellers out (``drop_flagged_labellers``). Weights are
worked out afresh at every fit, so a labeller flagged late loses their earlier labels'
weight too; nothing is deleted.

For the experiment: Krippendorff's alpha over every pair with two or more answers, and
the labeller-pair kappas. Statistics: app/interrater.py. Everything is read from the
``label`` and ``comparison`` tables; nothing is stored.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import combinations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.contract.choices import CANT_TELL, EQUAL, LEFT, RIGHT, SKIP
from app.contract.settings import LearningSettings
from app.interrater import cohen_kappa, krippendorff_alpha
from app.models import Comparison, Label, Labeller

PRIOR_RIGHT = 4.0
PRIOR_WRONG = 1.0
OUTCOMES = ("clip_a", "clip_b", "equal")
FLAG_BELOW = 0.63  # chosen on benchmarks/bench_crowd.py seeds 100-104 (docs/decisions/0013)
MIN_EVIDENCE = 10
MIN_SHARED_FOR_KAPPA = 10

RULE = (
    f"flagged: reliability below {FLAG_BELOW} with at least {MIN_EVIDENCE} gold answers and shared pairs; "
    f"reliability: mean of Beta({PRIOR_RIGHT:g} + right, {PRIOR_WRONG:g} + wrong), each gold answer right by the "
    "known answer, each answer on a shared pair right as far as the others' answers (trusted by their gold-only "
    "reliability) say it is; equal against a better clip counts half"
)


PRIOR_MEAN = PRIOR_RIGHT / (PRIOR_RIGHT + PRIOR_WRONG)


def label_weight(reliability: float, flagged: bool, *, weighted: bool = True, drop_flagged: bool = True) -> float:
    """The weight a labeller's labels get in the reward fit (module docstring): with
    ``weighted`` off every labeller's weigh 1, but a flagged one's still 0 under ``drop_flagged``."""
    if flagged and drop_flagged:
        return 0.0
    if not weighted:
        return 1.0
    return max(0.0, 2.0 * reliability - 1.0) / (2.0 * PRIOR_MEAN - 1.0)


@dataclass(frozen=True)
class Answer:
    """One label as quality needs it."""

    labeller_id: int
    comparison_id: int
    choice: str
    outcome: str | None  # clip_a, clip_b, equal; None for cant_tell and skip
    response_ms: int | None
    gold_answer: str | None  # the pair's known answer; None for an ordinary pair


@dataclass(frozen=True)
class LabellerQuality:
    labeller_id: int
    name: str
    labels: int
    answered: int
    gold_answered: int
    gold_correct: int
    gold_accuracy: float | None
    shared_pairs: int
    agreement: float | None
    kappa_mean: float | None
    median_response_ms: float | None
    skip_share: float | None
    cant_tell_share: float | None
    reliability: float
    flagged: bool
    flag_reason: str | None


@dataclass(frozen=True)
class PairKappa:
    labeller_a_id: int
    labeller_b_id: int
    shared: int
    kappa: float | None


@dataclass(frozen=True)
class ExperimentQuality:
    labellers: list[LabellerQuality]
    alpha: float | None  # Krippendorff's alpha over every pair with two or more answers
    alpha_pairs: int  # the pairs it is computed over
    kappas: list[PairKappa]


def score(answer: str, truth: str) -> float:
    """How right ``answer`` is if ``truth`` is the pair's outcome: 1, ½ where exactly one of
    them is ``equal`` (an equal label is the fit's 0.5 target), 0 for the opposite clip."""
    if answer == truth:
        return 1.0
    return 0.5 if EQUAL in (answer, truth) else 0.0


def beta_mean(right: float, trials: float) -> float:
    """The reliability prior updated with ``right`` out of ``trials`` answers."""
    return (PRIOR_RIGHT + right) / (PRIOR_RIGHT + PRIOR_WRONG + trials)


def expected_score(mine: str, others: Sequence[tuple[str, float]]) -> float:
    """The expected ``score`` of ``mine`` under the truth that ``others`` (each an answer
    and its labeller's reliability r) point to: the one-coin model of the module docstring."""
    post = {}
    for truth in OUTCOMES:
        likelihood = 1.0
        for theirs, r in others:
            likelihood *= r if theirs == truth else (1.0 - r) / 2.0
        post[truth] = likelihood
    total = sum(post.values())
    return sum(p * score(mine, truth) for truth, p in post.items()) / total


def outcome(choice: str, left_clip_id: int, right_clip_id: int, clip_a_id: int) -> str | None:
    """A label's answer against the pair's own clips (the side shown does not matter)."""
    if choice == EQUAL:
        return "equal"
    if choice in (LEFT, RIGHT):
        chosen = left_clip_id if choice == LEFT else right_clip_id
        return "clip_a" if chosen == clip_a_id else "clip_b"
    return None


def fit_weight(q: LabellerQuality, settings: LearningSettings) -> float:
    """``label_weight`` of this labeller under an experiment's settings."""
    return label_weight(
        q.reliability, q.flagged, weighted=settings.reliability_weights, drop_flagged=settings.drop_flagged_labellers
    )


def labeller_weights(session: Session, experiment_id: int, settings: LearningSettings) -> dict[int, tuple[float, bool]]:
    """Per labeller of the experiment: (the weight their labels get in the reward fit, flagged)."""
    quality = experiment_quality(session, experiment_id)
    return {q.labeller_id: (fit_weight(q, settings), q.flagged) for q in quality.labellers}


def load_answers(session: Session, experiment_id: int) -> list[Answer]:
    rows = session.execute(
        select(
            Label.labeller_id,
            Label.comparison_id,
            Label.choice,
            Label.left_clip_id,
            Label.right_clip_id,
            Label.response_ms,
            Comparison.clip_a_id,
            Comparison.gold_answer,
        )
        .join(Comparison, Comparison.id == Label.comparison_id)
        .where(Label.experiment_id == experiment_id)
        .order_by(Label.id)
    )
    return [
        Answer(lid, cid, choice, outcome(choice, left, right, clip_a), ms, gold)
        for lid, cid, choice, left, right, ms, clip_a, gold in rows
    ]


def experiment_quality(session: Session, experiment_id: int) -> ExperimentQuality:
    """The quality of every labeller who labelled this experiment (by labeller id)."""
    answers = load_answers(session, experiment_id)
    ids = sorted({a.labeller_id for a in answers})
    names = dict(session.execute(select(Labeller.id, Labeller.name).where(Labeller.id.in_(ids))).all()) if ids else {}
    return assess(answers, names)


def assess(answers: Sequence[Answer], names: dict[int, str]) -> ExperimentQuality:
    """The statistics of the module docstring from the answers alone."""
    by_pair: dict[int, dict[int, str]] = defaultdict(dict)  # comparison -> labeller -> outcome
    for a in answers:
        if a.outcome is not None:
            by_pair[a.comparison_id][a.labeller_id] = a.outcome
    kappas = _kappas(by_pair.values())
    per_labeller: dict[int, list[Answer]] = defaultdict(list)
    for a in answers:
        per_labeller[a.labeller_id].append(a)
    gold_only = {lid: _gold_reliability(own) for lid, own in per_labeller.items()}
    rows = [
        _labeller(lid, names.get(lid, str(lid)), own, by_pair, kappas, gold_only)
        for lid, own in sorted(per_labeller.items())
    ]
    pairable = [list(v.values()) for v in by_pair.values() if len(v) >= 2]
    return ExperimentQuality(rows, krippendorff_alpha(pairable), len(pairable), kappas)


def _kappas(pairs: Iterable[dict[int, str]]) -> list[PairKappa]:
    couples: dict[tuple[int, int], list[tuple[str, str]]] = defaultdict(list)
    for answers in pairs:
        for i, j in combinations(sorted(answers), 2):
            couples[(i, j)].append((answers[i], answers[j]))
    return [
        PairKappa(i, j, len(items), cohen_kappa(items))
        for (i, j), items in sorted(couples.items())
        if len(items) >= MIN_SHARED_FOR_KAPPA
    ]


def _gold_reliability(own: Sequence[Answer]) -> float:
    gold = [score(a.outcome, a.gold_answer) for a in own if a.outcome is not None and a.gold_answer is not None]
    return beta_mean(sum(gold), len(gold))


def _share(part: float, whole: float) -> float | None:
    return part / whole if whole else None


def _labeller(
    lid: int,
    name: str,
    own: list[Answer],
    by_pair: dict[int, dict[int, str]],
    kappas: list[PairKappa],
    gold_only: dict[int, float],
) -> LabellerQuality:
    answered = [a for a in own if a.outcome is not None]
    gold = [a for a in answered if a.gold_answer is not None]
    gold_correct = sum(a.outcome == a.gold_answer for a in gold)
    agree = couples = 0
    shared = shared_ordinary = 0
    right = sum(score(a.outcome, a.gold_answer) for a in gold if a.outcome and a.gold_answer)
    trials = float(len(gold))
    for a in answered:
        others = [(o, who) for who, o in by_pair[a.comparison_id].items() if who != lid]
        if not others or a.outcome is None:
            continue
        same = sum(o == a.outcome for o, _ in others)
        agree, couples, shared = agree + same, couples + len(others), shared + 1
        if a.gold_answer is None:
            shared_ordinary += 1
            right += expected_score(a.outcome, [(o, gold_only[who]) for o, who in others])
            trials += 1.0
    reliability = beta_mean(right, trials)
    evidence = len(gold) + shared_ordinary
    flagged = evidence >= MIN_EVIDENCE and reliability < FLAG_BELOW
    mine = [k.kappa for k in kappas if lid in (k.labeller_a_id, k.labeller_b_id) and k.kappa is not None]
    times = [a.response_ms for a in own if a.response_ms is not None]
    return LabellerQuality(
        labeller_id=lid,
        name=name,
        labels=len(own),
        answered=len(answered),
        gold_answered=len(gold),
        gold_correct=gold_correct,
        gold_accuracy=_share(gold_correct, len(gold)),
        shared_pairs=shared,
        agreement=_share(agree, couples),
        kappa_mean=statistics.fmean(mine) if mine else None,
        median_response_ms=float(statistics.median(times)) if times else None,
        skip_share=_share(sum(a.choice == SKIP for a in own), len(own)),
        cant_tell_share=_share(sum(a.choice == CANT_TELL for a in own), len(own)),
        reliability=reliability,
        flagged=flagged,
        flag_reason=(
            f"reliability {reliability:.2f} is below {FLAG_BELOW} over {len(gold)} gold answers "
            f"({gold_correct} right) and {shared_ordinary} shared pairs"
            if flagged
            else None
        ),
    )
