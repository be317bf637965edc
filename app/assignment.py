"""Which pair a labeller sees next: the one rule, in one function (``next_assignments``).

The rule, in order:

1. The labeller's own live assignments (unanswered, lease not expired) come first:
   pairs they just undid, then oldest first. A page that reloads gets the same pair back.
2. Then new pairs from the experiment, highest ``priority`` first, ties oldest first,
   among comparisons that still want labels. A comparison wants ``labels_wanted``
   answers from different labellers; it is *available* to labeller L while
   ``labels_done`` + live leases held by others < ``labels_wanted`` and L has neither
   labelled it (any choice, skip included: a skipped pair is never offered to the same
   labeller again) nor holds a lease on it.
3. Which clip is on the left is drawn per assignment and stored with it; the label
   copies it, so a preference is always stored against clip ids.
4. Gold pairs (app/gold.py) are mixed in: each new pair is, with probability the
   experiment's ``gold_rate``, the oldest gold pair the labeller has neither answered
   (any choice) nor leased, instead of the next ordinary one. A gold pair has no slots:
   every labeller gets it once. Gold is only mixed into ordinary work: a labeller with
   no ordinary pair left gets nothing, gold or not, so an empty queue means the same as
   ever and a run of gold pairs at the end never gives gold away. Step 2 never hands out
   a gold pair, and ``queue_remaining`` counts only ordinary pairs (and the labeller's
   own open leases).

Leases expire after ``settings.lease_seconds``; an expired, unanswered lease no longer
holds a slot. An answered lease ends at the answer (``expires_at`` is set to the answer
time), so a live lease is ``completed_at IS NULL AND expires_at > now``.

Concurrency: two labellers asking at the same moment must never both get the last slot
of a pair.

- SQLite: every read-write transaction starts with ``BEGIN IMMEDIATE`` (app/db.py), so
  the candidate query and the insert of the lease run under the database write lock:
  nobody can claim in between.
- PostgreSQL: candidates are read with ``SELECT ... FOR UPDATE OF comparison SKIP
  LOCKED``, so a concurrent claimer skips the rows this transaction is claiming instead
  of waiting for them. Locking alone is not enough under READ COMMITTED: the candidate
  query's snapshot can predate a claim that committed just before we got the lock (the
  other claimer inserted an assignment but did not change the comparison row, so
  PostgreSQL does not re-check the row). So after taking the locks we re-count slots in
  a new statement, whose snapshot sees every claim that committed before our lock was
  granted; any later claimer has to wait for (or skip) our lock. Label writes lock the
  comparison row too (app/labelling.py), so ``labels_done`` is read under the same lock.
"""

from __future__ import annotations

import datetime as dt
import random
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

from sqlalchemy import (
    BindParameter,
    ColumnElement,
    Exists,
    Integer,
    ScalarSelect,
    Select,
    and_,
    bindparam,
    exists,
    func,
    insert,
    select,
    update,
)
from sqlalchemy.orm import Session, aliased

from app.gold import experiment_gold_rate
from app.models import Assignment, Comparison, Experiment, Label, UTCDateTime, utcnow
from app.studies.quota import pairs_allowed


@dataclass(frozen=True, slots=True)
class Lease:
    """An open assignment as the queue hands it out (a row of ``assignment``, not an ORM object)."""

    id: int
    comparison_id: int
    experiment_id: int
    left_clip_id: int
    right_clip_id: int
    expires_at: dt.datetime


MAX_QUEUE = 5
# How many times to retry the claim when a PostgreSQL re-check finds a candidate taken.
_CLAIM_ATTEMPTS = 5

_rng = random.SystemRandom()

# Statements are built once with these named parameters and reused: building and
# hashing a statement with correlated subqueries costs far more Python time than
# SQLite needs to run it.
LABELLER = bindparam("labeller_id", type_=Integer())
EXPERIMENT = bindparam("experiment_id", type_=Integer())
NOW = bindparam("now", type_=UTCDateTime())


def _is_live(a: Any, now: BindParameter[dt.datetime] = NOW) -> ColumnElement[bool]:
    """``a``: an aliased Assignment or the assignment table's columns (``_T.c``)."""
    return and_(a.completed_at.is_(None), a.expires_at > now)


def _others_live_leases() -> ScalarSelect[int]:
    """Scalar subquery: live leases on the current comparison held by other labellers."""
    other = aliased(Assignment)
    return (
        select(func.count())
        .where(other.comparison_id == Comparison.id, other.labeller_id != LABELLER, _is_live(other))
        .correlate(Comparison)
        .scalar_subquery()
    )


def _labelled_by() -> Exists:
    return exists().where(Label.comparison_id == Comparison.id, Label.labeller_id == LABELLER)


def _leased_by() -> Exists:
    mine = aliased(Assignment)
    return exists().where(mine.comparison_id == Comparison.id, mine.labeller_id == LABELLER, _is_live(mine))


def available_condition(gold: bool = False) -> ColumnElement[bool]:
    """SQL condition on ``Comparison``: an ordinary pair with a free slot (``gold``: a gold
    pair) that labeller :labeller_id may take at :now."""
    if gold:
        return and_(
            Comparison.needs_labels == True,  # noqa: E712  (index column; `IS true` defeats the index)
            Comparison.is_gold == True,  # noqa: E712
            ~_labelled_by(),
            ~_leased_by(),
        )
    return and_(
        Comparison.needs_labels == True,  # noqa: E712
        Comparison.is_gold == False,  # noqa: E712
        ~_labelled_by(),
        ~_leased_by(),
        Comparison.labels_done + _others_live_leases() < Comparison.labels_wanted,
    )


@cache
def _free_slot_stmt() -> Select[int, int, int, bool]:
    return select(Comparison.labels_done, Comparison.labels_wanted, _others_live_leases(), Comparison.is_gold).where(
        Comparison.id == bindparam("comparison_id")
    )


_T = Assignment.__table__
_LEASE_COLUMNS = (
    _T.c.id,
    _T.c.comparison_id,
    _T.c.experiment_id,
    _T.c.left_clip_id,
    _T.c.right_clip_id,
    _T.c.expires_at,
)


@cache
def _own_open_stmt() -> Select[int, int, int, int, int, dt.datetime]:
    return (
        select(*_LEASE_COLUMNS)
        .where(_T.c.labeller_id == LABELLER, _T.c.experiment_id == EXPERIMENT, _is_live(_T.c))
        .order_by(_T.c.reopened_at.desc().nulls_last(), _T.c.created_at, _T.c.id)
        .limit(bindparam("n", type_=Integer()))
    )


_INSERT_LEASE = insert(_T).returning(_T.c.id)
_RENEW_LEASE = (
    update(_T)
    .where(_T.c.labeller_id == LABELLER, _T.c.comparison_id == bindparam("comparison_id"))
    .values(created_at=NOW, expires_at=bindparam("expires_at"), completed_at=None, reopened_at=None)
    .returning(*_LEASE_COLUMNS)
)


@cache
def _candidates_stmt(lock: bool, gold: bool = False) -> Select[int, int, int, bool]:
    # has_row: the labeller holds an old row for the pair (a lease that expired unanswered).
    old_row = aliased(Assignment)
    has_row = exists().where(old_row.comparison_id == Comparison.id, old_row.labeller_id == LABELLER)
    order = (Comparison.id,) if gold else (Comparison.priority.desc(), Comparison.id)
    stmt = (
        select(Comparison.id, Comparison.clip_a_id, Comparison.clip_b_id, has_row.label("has_row"))
        .where(Comparison.experiment_id == EXPERIMENT, available_condition(gold))
        .order_by(*order)
        .limit(bindparam("want", type_=Integer()))
    )
    return stmt.with_for_update(of=Comparison, skip_locked=True) if lock else stmt


@cache
def _recheck_stmt(gold: bool = False) -> Select[int]:
    return select(Comparison.id).where(Comparison.id.in_(bindparam("ids", expanding=True)), available_condition(gold))


def has_free_slot(session: Session, comparison_id: int, labeller_id: int, now: dt.datetime) -> bool:
    """Whether ``labeller_id`` could take a slot on this comparison now, ignoring their own lease.

    Used when an expired lease is answered late, or a skip is taken back: the answer is
    accepted only if it would not push the pair past ``labels_wanted``. A gold pair always
    has a slot. Call with the comparison row locked (app/labelling.py does).
    """
    done, wanted, others, gold = session.execute(
        _free_slot_stmt(), {"comparison_id": comparison_id, "labeller_id": labeller_id, "now": now}
    ).one()
    return bool(gold) or done + others < wanted


def own_open_assignments(
    session: Session, labeller_id: int, experiment_id: int, now: dt.datetime, limit: int = MAX_QUEUE
) -> list[Lease]:
    """The labeller's live leases in this experiment: just-undone first, then oldest first."""
    params = {"labeller_id": labeller_id, "experiment_id": experiment_id, "now": now, "n": limit}
    return [Lease(*row) for row in session.execute(_own_open_stmt(), params)]


def next_assignments(
    session: Session,
    labeller_id: int,
    experiment: Experiment,
    n: int = 1,
    *,
    lease_seconds: int,
    now: dt.datetime | None = None,
    rng: random.Random | None = None,
    gold_rate: float | None = None,
) -> list[Lease]:
    """Up to ``n`` open assignments for this labeller, by the rule in the module docstring.

    Writes the new leases (the caller commits). Returns an empty list when nothing is
    left for this labeller, or when the experiment is not active. ``gold_rate``: the
    experiment's setting unless given.
    """
    if not 1 <= n <= MAX_QUEUE:
        raise ValueError(f"n must be between 1 and {MAX_QUEUE}, got {n}")
    if experiment.status != "active":
        return []
    # Study participants: nothing before consent, nothing past their quota (app/studies/quota.py).
    n = pairs_allowed(session, labeller_id, experiment.id, n, now)
    if n == 0:
        return []
    now = now or utcnow()
    rng = rng or _rng
    rate = experiment_gold_rate(experiment) if gold_rate is None else gold_rate
    result = own_open_assignments(session, labeller_id, experiment.id, now, n)
    attempts = 0
    while len(result) < n and attempts < _CLAIM_ATTEMPTS:
        attempts += 1
        claimed, exhausted = _claim(session, labeller_id, experiment.id, n - len(result), lease_seconds, now, rng, rate)
        result.extend(claimed)
        if exhausted:
            break
    return result


def _available(session: Session, params: dict[str, Any], want: int, *, gold: bool) -> tuple[list[Any], bool]:
    """Up to ``want`` pairs this labeller may take now, locked on PostgreSQL; the bool says
    there were fewer candidates than ``want`` (none were lost to a concurrent claim)."""
    postgres = session.get_bind().dialect.name == "postgresql"
    candidates = session.execute(_candidates_stmt(postgres, gold), {**params, "want": want}).all()
    if not candidates:
        return [], True
    if postgres:
        # The re-check described in the module docstring: a fresh statement, rows locked.
        still = set(session.scalars(_recheck_stmt(gold), {**params, "ids": [c.id for c in candidates]}))
        fresh = [c for c in candidates if c.id in still]
    else:
        fresh = list(candidates)
    return fresh, len(candidates) < want and len(fresh) == len(candidates)


def _claim(
    session: Session,
    labeller_id: int,
    experiment_id: int,
    want: int,
    lease_seconds: int,
    now: dt.datetime,
    rng: random.Random,
    gold_rate: float = 0.0,
) -> tuple[list[Lease], bool]:
    """Claim up to ``want`` new pairs, each gold with probability ``gold_rate`` (rule 4);
    the bool says no more ordinary candidates exist right now."""
    params = {"labeller_id": labeller_id, "experiment_id": experiment_id, "now": now}
    ordinary, exhausted = _available(session, params, want, gold=False)
    if not ordinary:  # no ordinary work: no gold either (rule 4)
        return [], exhausted
    slots = [rng.random() < gold_rate for _ in range(want)] if gold_rate > 0 else [False] * want
    gold = _available(session, params, sum(slots), gold=True)[0] if any(slots) else []
    # Each slot drawn gold takes a gold pair; where gold ran out, an ordinary pair fills in.
    fresh = []
    for is_gold_slot in slots:
        source = gold if is_gold_slot and gold else ordinary
        if source:
            fresh.append(source.pop(0))
    expires = now + dt.timedelta(seconds=lease_seconds)
    claimed: list[Lease] = []
    for c in fresh:
        if c.has_row:
            # The row is unique per (comparison, labeller): an old one (a lease that expired
            # unanswered) is renewed, keeping its sides.
            row = session.execute(
                _RENEW_LEASE, {"labeller_id": labeller_id, "comparison_id": c.id, "now": now, "expires_at": expires}
            ).one()
            claimed.append(Lease(*row))
            continue
        left, right = (c.clip_a_id, c.clip_b_id) if rng.random() < 0.5 else (c.clip_b_id, c.clip_a_id)
        values = {
            "experiment_id": experiment_id,
            "comparison_id": c.id,
            "labeller_id": labeller_id,
            "left_clip_id": left,
            "right_clip_id": right,
            "created_at": now,
            "expires_at": expires,
        }
        lease_id = session.execute(_INSERT_LEASE, values).scalar_one()
        claimed.append(Lease(lease_id, c.id, experiment_id, left, right, expires))
    return claimed, exhausted


def queue_remaining() -> ColumnElement[int]:
    """Scalar SQL expression: pairs labeller :labeller_id could still be given in :experiment_id at :now.

    = ordinary pairs still wanting labels − those this labeller labelled − those whose
    free slots are all leased by others (own live leases stay counted: they are in the
    queue), + the labeller's own open leases on gold pairs. Gold pairs are otherwise left
    out (rule 4: they come only with ordinary work, so counting them would say there is
    work when there is none, and give gold away). Written as counts so each walks an
    index instead of testing every open pair.
    """
    ordinary = (Comparison.needs_labels == True, Comparison.is_gold == False)  # noqa: E712
    open_pairs = (
        select(func.count())
        .select_from(Comparison)
        .where(Comparison.experiment_id == EXPERIMENT, *ordinary)
        .scalar_subquery()
    )
    labelled_open = (
        select(func.count())
        .select_from(Label)
        .join(Comparison, Comparison.id == Label.comparison_id)
        .where(Label.labeller_id == LABELLER, Label.experiment_id == EXPERIMENT, *ordinary)
        .scalar_subquery()
    )
    mine = aliased(Assignment)
    own_gold = (
        select(func.count())
        .select_from(mine)
        .join(Comparison, Comparison.id == mine.comparison_id)
        .where(
            mine.labeller_id == LABELLER,
            mine.experiment_id == EXPERIMENT,
            _is_live(mine),
            Comparison.is_gold == True,  # noqa: E712
        )
        .scalar_subquery()
    )
    leased = aliased(Assignment)
    leased_by_others = select(leased.comparison_id).where(
        leased.experiment_id == EXPERIMENT, _is_live(leased), leased.labeller_id != LABELLER
    )
    full_for_me = (
        select(func.count())
        .select_from(Comparison)
        .where(
            Comparison.id.in_(leased_by_others),
            *ordinary,
            ~_labelled_by(),
            ~_leased_by(),
            Comparison.labels_done + _others_live_leases() >= Comparison.labels_wanted,
        )
        .scalar_subquery()
    )
    return open_pairs - labelled_open - full_for_me + own_gold


__all__: Sequence[str] = (
    "MAX_QUEUE",
    "Lease",
    "available_condition",
    "has_free_slot",
    "next_assignments",
    "own_open_assignments",
    "queue_remaining",
)
