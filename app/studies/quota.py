"""What a study participant may still be given: the hook ``app.assignment.next_assignments`` calls.

A labeller who is no study's participant is not limited. A participant is given pairs
only in their study's experiment, only after consenting, only while the study is open,
and only as many as their quota still needs: ``quota`` − their usable labels (left,
right, equal; ``app.contract.choices.USABLE_CHOICES``), counting the pairs they already
hold. The first time the quota is found met, the participant's ``completed_at`` is set;
from then on they are given nothing, whatever happens to their labels.
"""

from __future__ import annotations

import datetime as dt
from functools import cache

from sqlalchemy import Connection, Integer, Select, bindparam, func, select, update
from sqlalchemy.orm import Session

from app.contract.choices import USABLE_CHOICES
from app.models import Label, Participant, Study, utcnow

_LABELLER = bindparam("labeller_id", type_=Integer())


@cache
def participant_stmt() -> Select[int, int, int, str, int, str, dt.datetime | None, dt.datetime | None]:
    """The labeller's (``:labeller_id``) participant row with its study's fields: no row
    for a labeller who is no study's participant."""
    return (
        select(
            Participant.id,
            Study.id.label("study_id"),
            Study.experiment_id,
            Study.slug,
            Study.quota,
            Study.status,
            Participant.consented_at,
            Participant.completed_at,
        )
        .join(Study, Study.id == Participant.study_id)
        .where(Participant.labeller_id == _LABELLER)
    )


@cache
def _usable_stmt() -> Select[int]:
    return (
        select(func.count())
        .select_from(Label)
        .where(
            Label.labeller_id == _LABELLER,
            Label.experiment_id == bindparam("experiment_id", type_=Integer()),
            Label.choice.in_(sorted(USABLE_CHOICES)),
        )
    )


def usable_labels(session: Session | Connection, labeller_id: int, experiment_id: int) -> int:
    return session.execute(_usable_stmt(), {"labeller_id": labeller_id, "experiment_id": experiment_id}).scalar_one()


def quota_left(session: Session | Connection, labeller_id: int, experiment_id: int) -> int | None:
    """Usable labels this participant still owes in this experiment; 0 once they are done,
    when the study is closed, or in another experiment; None: not a study participant."""
    row = session.execute(participant_stmt(), {"labeller_id": labeller_id}).first()
    if row is None:
        return None
    if row.experiment_id != experiment_id or row.status != "open" or row.completed_at is not None:
        return 0
    return max(0, row.quota - usable_labels(session, labeller_id, experiment_id))


def pairs_allowed(
    session: Session, labeller_id: int, experiment_id: int, n: int, now: dt.datetime | None = None
) -> int:
    """How many of the ``n`` pairs asked for this labeller may be given (the rule above).

    Runs in the queue's write transaction; records the completion when it finds the quota met."""
    row = session.execute(participant_stmt(), {"labeller_id": labeller_id}).first()
    if row is None:
        return n
    if row.experiment_id != experiment_id or row.consented_at is None or row.completed_at is not None:
        return 0
    left = row.quota - usable_labels(session, labeller_id, experiment_id)
    if left <= 0:
        mark_completed(session, row.id, now)
        return 0
    return min(n, left) if row.status == "open" else 0


def mark_completed(session: Session, participant_id: int, now: dt.datetime | None = None) -> None:
    """Set ``completed_at`` once (a second call keeps the first time)."""
    session.execute(
        update(Participant)
        .where(Participant.id == participant_id, Participant.completed_at.is_(None))
        .values(completed_at=now or utcnow())
    )
