"""Gold pairs: comparisons whose answer the operator knows, used to measure labellers.

The rules, in one place (the API, ``preflab gold`` and the dashboard all call these):

- An operator marks a pair gold with its known answer: which of the pair's clips is
  better, or that they are equal. The worker can add gold pairs of its own (setting
  ``auto_gold_share``; the rule is trainer/worker/gold.py's), stored the same way. The answer is stored against the pair's own clips
  (``clip_a``/``clip_b``/``equal``), never against the sides a labeller was shown.
- A gold pair is offered to every labeller once (app/assignment.py mixes it into the
  queue at the experiment's ``gold_rate``): it never fills up (``needs_labels`` stays
  true) and the worker never retires it (trainer/worker/pairs.py skips gold pairs).
- Nothing a labeller receives says a pair is gold: the assignment and the label look
  exactly like any other.
- A labeller's answer on a gold pair is an ordinary label: it is exported and it trains
  the reward model like any other answer. The known answer itself is never a label; it
  only scores the labellers' answers (app/quality.py).
- Marking a pair that already has labels keeps them; they are scored too. Unmarking
  keeps every label and makes the pair an ordinary one again (it wants
  ``labels_wanted`` answers, counting those it has).
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.experiment_config import experiment_settings
from app.models import GOLD_ANSWERS, Comparison, Experiment

EQUAL = "equal"
assert EQUAL in GOLD_ANSWERS


def experiment_gold_rate(experiment: Experiment) -> float:
    """The experiment's ``gold_rate`` setting (its config over the env's preset)."""
    return experiment_settings(experiment).gold_rate


class GoldError(ValueError):
    """A known answer that does not fit the pair (the API answers 422)."""


def answer_for(comparison: Comparison, better_clip_id: int | None, equal: bool) -> str:
    """The stored answer for "``better_clip_id`` is better" or "the clips are equal"."""
    if equal and better_clip_id is not None:
        raise GoldError("give either better_clip_id or equal, not both")
    if equal:
        return EQUAL
    if better_clip_id is None:
        raise GoldError("say which clip is better (better_clip_id) or that they are equal (equal: true)")
    if better_clip_id == comparison.clip_a_id:
        return "clip_a"
    if better_clip_id == comparison.clip_b_id:
        return "clip_b"
    raise GoldError(
        f"clip {better_clip_id} is not in comparison {comparison.id}; "
        f"its clips are {comparison.clip_a_id} and {comparison.clip_b_id}"
    )


def better_clip(comparison: Comparison) -> int | None:
    """The clip id the known answer prefers; None for equal or a pair that is not gold."""
    if comparison.gold_answer == "clip_a":
        return comparison.clip_a_id
    if comparison.gold_answer == "clip_b":
        return comparison.clip_b_id
    return None


def mark_gold(session: Session, comparison: Comparison, better_clip_id: int | None, equal: bool = False) -> None:
    """Make ``comparison`` a gold pair with this known answer (or change its answer)."""
    answer = answer_for(comparison, better_clip_id, equal)
    # Locked like every label write (app/labelling.py) so needs_labels is not raced.
    session.refresh(comparison, with_for_update=True)
    comparison.is_gold = True
    comparison.gold_answer = answer
    comparison.needs_labels = True
    session.flush()


def unmark_gold(session: Session, comparison: Comparison) -> None:
    """Make ``comparison`` an ordinary pair again; its labels stay."""
    session.refresh(comparison, with_for_update=True)
    comparison.is_gold = False
    comparison.gold_answer = None
    comparison.needs_labels = comparison.labels_done < comparison.labels_wanted
    session.flush()
