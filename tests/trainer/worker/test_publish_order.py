"""Publishing a new round's pairs never leaves a labeller with "nothing to label".

The worker inserts the new round's pairs before it retires the older rounds' unstarted
pairs (``trainer.worker.pairs.PairQueue.publish_pairs``). Checked on a real SQLite file
and a fresh PostgreSQL database through the worker's own code and the app's own assignment rule
(``app.assignment.next_assignments``), the one that ``GET /experiments/{id}/next`` runs:

- after every transaction the worker commits while publishing, a labeller who asks gets
  a pair (retiring first left a window with none: 8-61 of ~1,450 asks on PostgreSQL in
  benchmarks/bench_load.py);
- a worker killed between the insert and the retirement publishes again without
  duplicating a pair or losing a label, and the stale pairs go;
- a stale pair claimed in that window is kept, and the backlog is back within
  ``max_backlog`` once the retirement is done.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from app.assignment import next_assignments
from app.auth import create_labeller
from app.db import Database
from app.labelling import submit_label
from app.models import Assignment, Comparison, Experiment, Label, utcnow
from app.settings import Settings
from trainer.types import Segment
from tests.trainer.worker.support import publish_segments
from trainer.worker import ExperimentWorker

CLIPS = 6  # 15 possible pairs a round
MAX_BACKLOG = 10
PAIRS_ASKED = 12  # the pairs a round asks publish_pairs for: more than the room, so the bound decides
LEASE_S = 60


class Killed(BaseException):
    """The worker process dying (SIGKILL) at a chosen point: nothing after it runs."""


@dataclass
class Setup:
    db: Database  # the worker's connection
    app_db: Database  # the labellers' (the server's) connection
    worker: ExperimentWorker
    exp_id: int
    labellers: list[int]
    data_dir: Path


def _segments(r: int, clips: int = CLIPS) -> list[Segment]:
    rng = np.random.default_rng([r, 3])
    return [Segment.synthetic(rng, 20, round=r, start=i * 20) for i in range(clips)]


def publish_round(
    worker: ExperimentWorker, r: int, *, clips: int = CLIPS, pairs: int = PAIRS_ASKED
) -> tuple[int, list[int], list[Segment], int]:
    """Round ``r`` of ``clips`` synthetic segments, published (``publish_segments``)."""
    segments = _segments(r, clips)
    round_id, clip_ids, added = publish_segments(worker, r, segments, pairs)
    return round_id, clip_ids, segments, added


@pytest.fixture
def setup(migrated_url: str, tmp_path: Path) -> Iterator[Setup]:
    data_dir = tmp_path / "data"
    db = Database(Settings(data_dir=data_dir), url=migrated_url)
    app_db = Database(Settings(data_dir=data_dir), url=migrated_url)
    with app_db.session() as s:
        exp = Experiment(
            name="publish-order",
            env_id="Hopper-v5",
            config={"labels_per_pair": 1, "max_backlog": MAX_BACKLOG, "query_strategy": "uniform"},
        )
        s.add(exp)
        s.flush()
        exp_id = exp.id
        labellers = [create_labeller(s, f"lab-{i}")[0].id for i in range(3)]
    worker = ExperimentWorker(db, exp_id, data_dir=data_dir, worker_id="test-publish")
    try:
        yield Setup(db, app_db, worker, exp_id, labellers, data_dir)
    finally:
        db.dispose()
        app_db.dispose()


def ask_for_pair(app_db: Database, exp_id: int, labeller_id: int) -> int | None:
    """The pair ``GET /next`` would hand this labeller now, without keeping the lease."""
    with app_db.sessionmaker() as s:
        try:
            exp = s.get(Experiment, exp_id)
            leases = next_assignments(s, labeller_id, exp, lease_seconds=LEASE_S)
            return leases[0].comparison_id if leases else None
        finally:
            s.rollback()


def claim(app_db: Database, exp_id: int, labeller_id: int) -> Any:
    with app_db.session() as s:
        (lease,) = next_assignments(s, labeller_id, s.get(Experiment, exp_id), lease_seconds=LEASE_S)
    return lease


def pairs_of_round(db: Database, round_id: int) -> set[int]:
    with db.read_session() as s:
        return set(s.scalars(select(Comparison.id).where(Comparison.round_id == round_id)))


def open_pairs(worker: ExperimentWorker) -> int:
    with worker.db.read_session() as s:
        return worker.pairs.open_pairs(s)


def stale_round(st: Setup) -> tuple[int, int, int]:
    """Round 0 published; one pair labelled, one claimed (a live lease), the rest
    unstarted. Returns (round 0's id, the labelled pair, the claimed pair)."""
    round0, _, _, added = publish_round(st.worker, 0)
    assert added == MAX_BACKLOG
    done = claim(st.app_db, st.exp_id, st.labellers[0])
    with st.app_db.session() as s:
        submit_label(s, st.labellers[0], done.id, "left")
    held = claim(st.app_db, st.exp_id, st.labellers[0])
    return round0, done.comparison_id, held.comparison_id


def test_a_labeller_finds_a_pair_at_every_commit_of_a_round_change(setup: Setup):
    st = setup
    round0, labelled, held = stale_round(st)
    # Another labeller has had nothing of round 0 yet: 8 unstarted pairs wait for them.
    asker = st.labellers[1]
    assert ask_for_pair(st.app_db, st.exp_id, asker) is not None

    offered: list[int | None] = []
    plain_session = st.db.session

    @contextmanager
    def session_then_ask() -> Iterator[Any]:
        # Whatever the worker commits, the next labeller to ask sees right after.
        with plain_session() as s:
            yield s
        offered.append(ask_for_pair(st.app_db, st.exp_id, asker))

    st.db.session = session_then_ask  # type: ignore[method-assign]
    round1, _, _, added = publish_round(st.worker, 1)
    st.db.session = plain_session  # type: ignore[method-assign]

    assert len(offered) >= 3, offered  # round row, clip rows, and the pairs: several commits watched
    assert None not in offered, f"a labeller was told 'nothing to label' after commit {offered.index(None) + 1}: {offered}"
    new = pairs_of_round(st.db, round1)
    assert added == len(new) == MAX_BACKLOG - 1  # the held pair still counts against the bound
    # Round 0's unstarted pairs are gone; its labelled and its held pair stay.
    assert pairs_of_round(st.db, round0) == {labelled, held}
    assert open_pairs(st.worker) == MAX_BACKLOG
    # The new round's pairs come first.
    assert ask_for_pair(st.app_db, st.exp_id, asker) in new


def test_a_worker_killed_between_insert_and_retire_publishes_again_without_duplicates(setup: Setup):
    st = setup
    round0, labelled, held = stale_round(st)
    with st.db.read_session() as s:
        labels_before = s.execute(select(Label.id, Label.comparison_id, Label.choice)).all()

    plain_insert = st.worker.pairs.insert_comparisons

    def insert_then_die(round_id: int, pairs: list[tuple[int, int, float]]) -> int:
        plain_insert(round_id, pairs)
        raise Killed("killed after the insert committed")

    st.worker.pairs.insert_comparisons = insert_then_die  # type: ignore[method-assign]
    with pytest.raises(Killed):
        publish_round(st.worker, 1)
    round1 = st.worker.clips.round_row(1)
    first = pairs_of_round(st.db, round1)
    assert len(first) == MAX_BACKLOG - 1
    # Killed before the retirement: both rounds' pairs are open, labellers are served.
    assert len(pairs_of_round(st.db, round0)) == MAX_BACKLOG
    assert ask_for_pair(st.app_db, st.exp_id, st.labellers[1]) in first

    # The restarted worker (a new process: a new worker object) runs the stage again.
    again = ExperimentWorker(st.db, st.exp_id, data_dir=st.data_dir, worker_id="test-publish-2")
    publish_round(again, 1)
    with st.db.read_session() as s:
        rows = s.execute(select(Comparison.clip_a_id, Comparison.clip_b_id)).all()
        labels_after = s.execute(select(Label.id, Label.comparison_id, Label.choice)).all()
    unordered = [frozenset(p) for p in rows]
    assert len(unordered) == len(set(unordered)), "a clip pair was inserted twice"
    assert first <= pairs_of_round(st.db, round1), "pairs from before the kill were lost"
    assert pairs_of_round(st.db, round0) == {labelled, held}
    assert labels_after == labels_before
    assert open_pairs(st.worker) <= MAX_BACKLOG


def test_a_stale_pair_claimed_during_the_publish_is_kept_and_the_backlog_bound_holds(setup: Setup):
    st = setup
    round0, labelled, held = stale_round(st)
    late = st.labellers[2]
    claimed: list[int] = []
    plain_insert = st.worker.pairs.insert_comparisons

    def insert_then_a_claim_lands(round_id: int, pairs: list[tuple[int, int, float]]) -> int:
        added = plain_insert(round_id, pairs)
        # A labeller's claim of a round-0 pair commits between the worker's insert and its
        # retirement (its /next started before the new pairs were visible).
        with st.app_db.session() as s:
            comp = s.scalars(
                select(Comparison).where(Comparison.round_id == round0, Comparison.id.not_in([labelled, held]))
            ).first()
            now = utcnow()
            s.add(Assignment(experiment_id=st.exp_id, comparison_id=comp.id, labeller_id=late,
                             left_clip_id=comp.clip_a_id, right_clip_id=comp.clip_b_id,
                             created_at=now, expires_at=now + dt.timedelta(seconds=LEASE_S)))
            claimed.append(comp.id)
        return added

    st.worker.pairs.insert_comparisons = insert_then_a_claim_lands  # type: ignore[method-assign]
    round1, _, _, added = publish_round(st.worker, 1)

    assert added == MAX_BACKLOG - 1
    assert pairs_of_round(st.db, round0) == {labelled, held, claimed[0]}, "a claimed pair was deleted"
    # One new pair gave way to the surviving stale one: the bound holds again.
    assert len(pairs_of_round(st.db, round1)) == MAX_BACKLOG - 2
    assert open_pairs(st.worker) == MAX_BACKLOG
    with st.app_db.session() as s:
        lease = s.scalars(select(Assignment).where(Assignment.labeller_id == late)).one()
        submit_label(s, late, lease.id, "right")  # the late claimer's answer is stored
    with st.db.read_session() as s:
        n_labels = s.scalar(select(func.count()).select_from(Label).where(Label.comparison_id == claimed[0]))
    assert n_labels == 1
    assert open_pairs(st.worker) == MAX_BACKLOG - 1


def test_a_gold_pair_is_never_retired_and_never_counts_as_open(setup: Setup):
    """An operator marks an unstarted round-0 pair gold (app/gold.py): the next round's
    publish retires the other unstarted pairs but not it, and it takes no room in the
    backlog, which is the round's own pairs' (a gold pair is open for every labeller)."""
    from app.gold import mark_gold

    st = setup
    round0, _, _, _ = publish_round(st.worker, 0)
    with st.app_db.session() as s:
        gold = s.scalars(select(Comparison).where(Comparison.round_id == round0).order_by(Comparison.id)).first()
        mark_gold(s, gold, gold.clip_a_id)
        gold_id = gold.id
    assert open_pairs(st.worker) == MAX_BACKLOG - 1
    round1, _, _, added = publish_round(st.worker, 1)
    assert added == MAX_BACKLOG  # room for a full backlog: the gold pair is not in it
    assert pairs_of_round(st.db, round0) == {gold_id}
    assert open_pairs(st.worker) == MAX_BACKLOG
