"""The rules for answering, changing and undoing a label (what POST/PUT/DELETE /labels do).

- One label per (pair, labeller). Repeating the same answer is a no-op (idempotent, so a
  retried request after a lost response is safe); a *different* second answer is refused
  (409): changing an answer is explicit (``change_label``), never a silent overwrite.
- A gold pair (app/gold.py) takes answers like any other pair, but it never fills up:
  ``needs_labels`` stays true, so every labeller can answer it once.
- ``labels_done`` on the comparison counts every choice except ``skip``: left, right,
  equal and cant_tell are answers (a "can't tell" from a person is information about the
  pair, and re-asking others forever would stall it); a skip gives the slot back so
  someone else can answer. A skip is final for that labeller's queue (the pair is not
  offered to them again) until they undo it.
- A skip can be taken back (undo, or change to an answer) only while the pair still
  has a free slot; otherwise the pair would get more answers than it wants.
- An answer to an expired lease is accepted if the pair still has a free slot for the
  labeller; otherwise it is refused with 410 (the pair went to others meanwhile).
- A left/right answer may say how much better (``strength``: ``much`` or ``slightly``)
  where the experiment asks (its ``preference_strength`` setting); other choices never
  have one, and an experiment that does not ask refuses one (422). An answer without a
  strength is always taken (a REST client that does not know of strengths): it trains
  as a plain left/right. The strength is part of the answer: the same choice with
  another strength is a different answer.
- Only an active experiment takes answers, changes and undos; a paused or finished one
  refuses them (409, code ``experiment_paused`` / ``experiment_done``) and nothing is
  stored or changed. The labelling page keeps an answer refused for a pause and sends it
  when the experiment is active again.

Every function locks the comparison row first (``SELECT ... FOR UPDATE`` on
PostgreSQL; on SQLite the transaction already holds the write lock), so label counts and
lease counts are read and written under one lock (see app/assignment.py).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import bindparam, insert, or_, select, update
from sqlalchemy.orm import Session

from app.assignment import has_free_slot
from app.contract.choices import check_strength
from app.experiment_config import settings_for
from app.models import CHOICES, Assignment, Comparison, Experiment, Label, utcnow

# Choices that use up one of the comparison's labels_wanted slots.
COUNTED_CHOICES: frozenset[str] = frozenset(c for c in CHOICES if c != "skip")


# Built once (see app/assignment.py: statement building costs more than running it).
_A, _C, _L, _E = Assignment.__table__, Comparison.__table__, Label.__table__, Experiment.__table__
_ASSIGNMENT_AND_LOCK = (
    select(
        _A.c.comparison_id,
        _A.c.left_clip_id,
        _A.c.right_clip_id,
        _A.c.expires_at,
        _A.c.completed_at,
        _C.c.experiment_id,
        _E.c.status,
        _E.c.env_id,
        _E.c.config,
    )
    .join(_C, _C.c.id == _A.c.comparison_id)
    .join(_E, _E.c.id == _C.c.experiment_id)
    .where(_A.c.id == bindparam("assignment_id"), _A.c.labeller_id == bindparam("labeller_id"))
    .with_for_update(of=_C)
)
_INSERT_LABEL = insert(_L).returning(_L.c.id)
_END_LEASE = (
    update(_A)
    .where(_A.c.id == bindparam("assignment_id"))
    .values(completed_at=bindparam("now"), expires_at=bindparam("expires_at"))
)
# SET expressions read the old row, so both use labels_done before the change.
_COUNT = (
    update(_C)
    .where(_C.c.id == bindparam("comparison_id"))
    .values(
        labels_done=_C.c.labels_done + bindparam("delta"),
        # A gold pair never fills up: every labeller answers it once (app/gold.py).
        needs_labels=or_(_C.c.is_gold, (_C.c.labels_done + bindparam("delta")) < _C.c.labels_wanted),
    )
)
_OWN_LABEL = select(Label).where(
    Label.comparison_id == bindparam("comparison_id"), Label.labeller_id == bindparam("labeller_id")
)


class LabelError(Exception):
    """A refused label operation; ``status_code`` is the HTTP status the API answers with,
    ``code`` (where set) a name a client can act on without reading the message."""

    status_code = 400

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.code = code


class NotFound(LabelError):
    status_code = 404


class Conflict(LabelError):
    status_code = 409


class Gone(LabelError):
    status_code = 410


class Unprocessable(LabelError):
    """Answered in FastAPI's own 422 shape (a list of ``{loc, msg, type}``), as every 422 is."""

    status_code = 422

    def __init__(self, message: str, loc: tuple[str, ...] = ("body",)) -> None:
        super().__init__(message)
        self.loc = loc


# Experiment status -> (code, what the labeller is told).
_CLOSED = {
    "paused": ("experiment_paused", "is paused: it takes no answers until an admin resumes it"),
    "done": ("experiment_done", "is finished: it takes no more answers"),
}


def check_open(experiment_id: int, experiment_status: str) -> None:
    """Refuse (409) any change of labels in an experiment that is not active."""
    if experiment_status in _CLOSED:
        code, why = _CLOSED[experiment_status]
        raise Conflict(f"experiment {experiment_id} {why}; nothing was stored or changed", code)


def _check_open_for(session: Session, comparison: Comparison) -> Experiment:
    experiment = session.get(Experiment, comparison.experiment_id)
    if experiment is None:  # deleted under the label (cascade race)
        raise NotFound(f"experiment {comparison.experiment_id} no longer exists")
    check_open(experiment.id, experiment.status)
    return experiment


def _check_choice(choice: str, strength: str | None = None) -> None:
    if choice not in CHOICES:
        raise LabelError(f"unknown choice {choice!r}; expected one of {', '.join(CHOICES)}")
    try:
        check_strength(choice, strength)
    except ValueError as exc:
        raise Unprocessable(f"{exc}; nothing was stored or changed", ("body", "strength")) from None


def asks_strength(env_id: str, config: dict[str, Any] | None) -> bool:
    """Whether the experiment asks how much better (its ``preference_strength`` setting)."""
    return settings_for(env_id, config).preference_strength


def _check_strength_asked(experiment_id: int, env_id: str, config: dict[str, Any] | None, strength: str | None) -> None:
    if strength is not None and not asks_strength(env_id, config):
        raise Unprocessable(
            f"experiment {experiment_id} does not ask how much better (its preference_strength setting is off): "
            "send the answer without strength; nothing was stored or changed",
            ("body", "strength"),
        )


def _lock_comparison(session: Session, comparison_id: int) -> Comparison:
    comparison = session.get(Comparison, comparison_id, with_for_update=True, populate_existing=True)
    if comparison is None:  # the comparison was deleted under the assignment (cascade race)
        raise NotFound(f"comparison {comparison_id} no longer exists")
    return comparison


def _count(comparison: Comparison, delta: int) -> None:
    comparison.labels_done += delta
    comparison.needs_labels = comparison.is_gold or comparison.labels_done < comparison.labels_wanted


def _own_label(session: Session, labeller_id: int, label_id: int) -> Label:
    label = session.get(Label, label_id)
    if label is None or label.labeller_id != labeller_id:
        # Someone else's label reads exactly like a missing one: ids say nothing.
        raise NotFound(f"you have no label {label_id}; list yours with GET /api/v1/labels/mine")
    return label


def submit_label(
    session: Session,
    labeller_id: int,
    assignment_id: int,
    choice: str,
    response_ms: int | None = None,
    *,
    strength: str | None = None,
    now: dt.datetime | None = None,
    answered_at: dt.datetime | None = None,
) -> tuple[Label, bool]:
    """Answer an assignment. Returns ``(label, created)``; ``created`` is False for a repeat.
    ``answered_at`` is when the labeller answered by their client's clock, kept as given."""
    _check_choice(choice, strength)
    now = now or utcnow()
    # One query finds the assignment and locks its comparison row. This is the hot path
    # (every answer), so it reads columns and writes with prebuilt Core statements
    # instead of loading objects into the unit of work.
    row = session.execute(
        _ASSIGNMENT_AND_LOCK, {"assignment_id": assignment_id, "labeller_id": labeller_id}
    ).one_or_none()
    if row is None:  # unknown, or someone else's: the same answer, so ids say nothing
        raise NotFound(f"you have no assignment {assignment_id}; ask GET /api/v1/experiments/<id>/next for a pair")
    existing = session.scalar(_OWN_LABEL, {"comparison_id": row.comparison_id, "labeller_id": labeller_id})
    if existing is not None:
        if existing.choice == choice and existing.strength == strength:
            return existing, False
        said = existing.choice if existing.strength is None else f"{existing.choice} ({existing.strength})"
        raise Conflict(
            f"you already answered this pair with {said!r} (label {existing.id}); "
            f"change it with PUT /api/v1/labels/{existing.id} or undo it with DELETE /api/v1/labels/{existing.id}"
        )
    # After the repeat check: a retried answer that was stored before a pause is still a 200.
    check_open(row.experiment_id, row.status)
    _check_strength_asked(row.experiment_id, row.env_id, row.config, strength)
    expired = row.completed_at is None and row.expires_at <= now
    if expired and choice in COUNTED_CHOICES and not has_free_slot(session, row.comparison_id, labeller_id, now):
        raise Gone(
            f"assignment {assignment_id} expired at {row.expires_at.isoformat()} and the pair "
            "went to other labellers meanwhile; ask /next for a new pair"
        )
    values = {
        "experiment_id": row.experiment_id,
        "comparison_id": row.comparison_id,
        "labeller_id": labeller_id,
        "left_clip_id": row.left_clip_id,
        "right_clip_id": row.right_clip_id,
        "choice": choice,
        "strength": strength,
        "response_ms": response_ms,
        "created_at": now,
        "updated_at": now,
        "answered_at": answered_at,
    }
    label_id = session.execute(_INSERT_LABEL, values).scalar_one()
    session.execute(_END_LEASE, {"assignment_id": assignment_id, "now": now, "expires_at": min(row.expires_at, now)})
    if choice in COUNTED_CHOICES:
        session.execute(_COUNT, {"comparison_id": row.comparison_id, "delta": 1})
    return Label(id=label_id, **values), True


def change_label(
    session: Session,
    labeller_id: int,
    label_id: int,
    choice: str,
    response_ms: int | None = None,
    *,
    strength: str | None = None,
    now: dt.datetime | None = None,
) -> Label:
    """Change one's own answer (the label keeps its id and sides; ``updated_at`` moves).
    The new answer is ``choice`` with ``strength`` (none: the label's strength is cleared)."""
    _check_choice(choice, strength)
    now = now or utcnow()
    label = _own_label(session, labeller_id, label_id)
    comparison = _lock_comparison(session, label.comparison_id)
    experiment = _check_open_for(session, comparison)
    _check_strength_asked(experiment.id, experiment.env_id, experiment.config, strength)
    session.refresh(label)
    was, will = label.choice in COUNTED_CHOICES, choice in COUNTED_CHOICES
    if will and not was and not has_free_slot(session, comparison.id, labeller_id, now):
        raise Conflict(
            f"label {label_id} is a skip and the pair has since got all the answers it wants; your skip stays"
        )
    if label.choice == choice and label.strength == strength and response_ms is None:
        return label
    label.choice = choice
    label.strength = strength
    if response_ms is not None:
        label.response_ms = response_ms
    label.updated_at = now
    if will != was:
        _count(comparison, +1 if will else -1)
    session.flush()
    return label


def undo_label(
    session: Session,
    labeller_id: int,
    label_id: int,
    *,
    lease_seconds: int,
    now: dt.datetime | None = None,
) -> Assignment:
    """Delete one's own label and give the pair back to them as a fresh lease, same sides.

    Returns the reopened assignment; it goes first in the labeller's queue.
    """
    now = now or utcnow()
    label = _own_label(session, labeller_id, label_id)
    comparison = _lock_comparison(session, label.comparison_id)
    _check_open_for(session, comparison)
    session.refresh(label)
    counted = label.choice in COUNTED_CHOICES
    if not counted and not has_free_slot(session, comparison.id, labeller_id, now):
        raise Conflict(
            f"label {label_id} is a skip and the pair has since got all the answers it wants; your skip stays"
        )
    assignment = session.scalar(
        select(Assignment).where(Assignment.comparison_id == comparison.id, Assignment.labeller_id == labeller_id)
    )
    if assignment is None:  # labels written without an assignment (imports): make one
        assignment = Assignment(
            experiment_id=comparison.experiment_id,
            comparison_id=comparison.id,
            labeller_id=labeller_id,
            left_clip_id=label.left_clip_id,
            right_clip_id=label.right_clip_id,
            created_at=now,
            expires_at=now,
        )
        session.add(assignment)
    # The lease's sides are the label's sides: the labeller sees the pair as they answered it.
    assignment.left_clip_id, assignment.right_clip_id = label.left_clip_id, label.right_clip_id
    assignment.completed_at = None
    assignment.reopened_at = now
    assignment.expires_at = now + dt.timedelta(seconds=lease_seconds)
    session.delete(label)
    if counted:
        _count(comparison, -1)
    session.flush()
    return assignment
