"""The next-pair rule (app/assignment.py) and the label rules (app/labelling.py), on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import random
import threading
from collections import Counter

import pytest
from sqlalchemy import func, select

from app.assignment import next_assignments
from app.labelling import Conflict, Gone, change_label, submit_label, undo_label
from app.models import Assignment, Comparison, Experiment, Label, utcnow
from tests.app.api_support import add_labeller, opened, seed

LEASE = 600


def ask(db, labeller_id: int, experiment_id: int, n: int = 1, now: dt.datetime | None = None, rng=None) -> list[Assignment]:
    with db.session() as s:
        exp = s.get(Experiment, experiment_id)
        return next_assignments(s, labeller_id, exp, n, lease_seconds=LEASE, now=now, rng=rng)


def answer(db, labeller_id: int, assignment_id: int, choice: str = "left", now: dt.datetime | None = None) -> Label:
    with db.session() as s:
        label, _ = submit_label(s, labeller_id, assignment_id, choice, 900, now=now)
        return label


def done_counts(db) -> dict[int, tuple[int, bool]]:
    with db.read_session() as s:
        return {c.id: (c.labels_done, c.needs_labels) for c in s.scalars(select(Comparison))}


def assert_counts_consistent(db) -> None:
    """labels_done is exactly the number of non-skip labels, and needs_labels follows it."""
    with db.read_session() as s:
        counted = dict(
            s.execute(select(Label.comparison_id, func.count()).where(Label.choice != "skip").group_by(Label.comparison_id)).all()
        )
        for c in s.scalars(select(Comparison)):
            assert c.labels_done == counted.get(c.id, 0), c.id
            assert c.needs_labels == (c.labels_done < c.labels_wanted), c.id


def test_highest_priority_first_ties_oldest_first(migrated_url):
    seeded = seed(migrated_url, 4, priorities=[0.0, 5.0, 5.0, 1.0])
    lid, _ = add_labeller(migrated_url, "ann")
    order = []
    with opened(migrated_url) as db:
        while got := ask(db, lid, seeded.experiment_id):
            order.append(got[0].comparison_id)
            answer(db, lid, got[0].id)
    c = seeded.comparison_ids
    assert order == [c[1], c[2], c[3], c[0]]


def test_own_open_assignment_comes_back_until_answered(migrated_url):
    seeded = seed(migrated_url, 3)
    lid, _ = add_labeller(migrated_url, "ann")
    with opened(migrated_url) as db:
        first = ask(db, lid, seeded.experiment_id)[0]
        again = ask(db, lid, seeded.experiment_id)[0]
        assert (again.id, again.left_clip_id) == (first.id, first.left_clip_id)
        queue = ask(db, lid, seeded.experiment_id, n=3)
        assert [a.id for a in queue][0] == first.id
        assert len({a.comparison_id for a in queue}) == 3
        # Asking again for the queue hands out nothing new: the same three leases.
        assert [a.id for a in ask(db, lid, seeded.experiment_id, n=3)] == [a.id for a in queue]


def test_labelled_and_skipped_pairs_are_never_offered_again(migrated_url):
    seeded = seed(migrated_url, 4)
    ann, _ = add_labeller(migrated_url, "ann")
    bob, _ = add_labeller(migrated_url, "bob")
    with opened(migrated_url) as db:
        choices = ["left", "skip", "cant_tell", "skip"]
        answered = {}
        for choice in choices:
            a = ask(db, ann, seeded.experiment_id)[0]
            answer(db, ann, a.id, choice)
            answered[a.comparison_id] = choice
        assert ask(db, ann, seeded.experiment_id) == []
        # Skips gave their slots back; the answered pairs (cant_tell counts) are full.
        bob_got = []
        while got := ask(db, bob, seeded.experiment_id):
            bob_got.append(got[0].comparison_id)
            answer(db, bob, got[0].id, "right")
        assert sorted(bob_got) == sorted(c for c, ch in answered.items() if ch == "skip")
        assert all(not needs for _, needs in done_counts(db).values())
        assert_counts_consistent(db)


def test_overlap_k_distinct_labellers_and_no_more(migrated_url):
    seeded = seed(migrated_url, 1, labels_wanted=2)
    ids = [add_labeller(migrated_url, n)[0] for n in ("ann", "bob", "cat")]
    with opened(migrated_url) as db:
        a = ask(db, ids[0], seeded.experiment_id)
        b = ask(db, ids[1], seeded.experiment_id)
        assert len(a) == len(b) == 1 and a[0].comparison_id == b[0].comparison_id
        assert ask(db, ids[2], seeded.experiment_id) == []  # both slots leased
        answer(db, ids[0], a[0].id)
        assert ask(db, ids[2], seeded.experiment_id) == []  # one labelled, one leased
        answer(db, ids[1], b[0].id, "right")
        assert ask(db, ids[2], seeded.experiment_id) == []
        assert done_counts(db)[seeded.comparison_ids[0]] == (2, False)


def test_expired_lease_frees_the_pair_and_a_late_answer_is_refused(migrated_url):
    seeded = seed(migrated_url, 1)
    ann, _ = add_labeller(migrated_url, "ann")
    bob, _ = add_labeller(migrated_url, "bob")
    t0 = utcnow()
    later = t0 + dt.timedelta(seconds=LEASE + 1)
    with opened(migrated_url) as db:
        a = ask(db, ann, seeded.experiment_id, now=t0)[0]
        assert ask(db, bob, seeded.experiment_id, now=t0) == []
        b = ask(db, bob, seeded.experiment_id, now=later)[0]
        assert b.comparison_id == a.comparison_id
        with pytest.raises(Gone, match="expired"):
            answer(db, ann, a.id, "left", now=later)
        label = answer(db, bob, b.id, "right", now=later)
        assert label.choice == "right"
        with db.read_session() as s:
            assert s.scalar(select(func.count()).select_from(Label)) == 1
        # ann's lease, renewed when she asks again, is not re-offered either: the pair is full.
        assert ask(db, ann, seeded.experiment_id, now=later) == []


def test_late_answer_is_accepted_while_the_pair_is_still_free(migrated_url):
    seeded = seed(migrated_url, 1)
    ann, _ = add_labeller(migrated_url, "ann")
    t0 = utcnow()
    with opened(migrated_url) as db:
        a = ask(db, ann, seeded.experiment_id, now=t0)[0]
        label = answer(db, ann, a.id, "equal", now=t0 + dt.timedelta(seconds=LEASE * 3))
        assert label.choice == "equal"
        assert done_counts(db)[a.comparison_id] == (1, False)


def test_left_side_is_random_per_assignment_and_copied_into_the_label(migrated_url):
    seeded = seed(migrated_url, 40)
    ann, _ = add_labeller(migrated_url, "ann")
    rng = random.Random(7)
    flipped = 0
    with opened(migrated_url) as db:
        with db.read_session() as s:
            pairs = {c.id: (c.clip_a_id, c.clip_b_id) for c in s.scalars(select(Comparison))}
        while got := ask(db, ann, seeded.experiment_id, n=5, rng=rng):
            for a in got:
                assert {a.left_clip_id, a.right_clip_id} == set(pairs[a.comparison_id])
                flipped += a.left_clip_id == pairs[a.comparison_id][1]
                label = answer(db, ann, a.id, "left")
                assert (label.left_clip_id, label.right_clip_id) == (a.left_clip_id, a.right_clip_id)
                assert label.chosen_clip_id == a.left_clip_id
    assert 8 <= flipped <= 32  # both layouts occur (binomial(40, 0.5); seeded)


def test_undo_gives_the_pair_back_first_with_the_same_sides(migrated_url):
    seeded = seed(migrated_url, 3)
    ann, _ = add_labeller(migrated_url, "ann")
    with opened(migrated_url) as db:
        first = ask(db, ann, seeded.experiment_id)[0]
        label = answer(db, ann, first.id, "left")
        nxt = ask(db, ann, seeded.experiment_id, n=2)  # two other pairs now open for ann
        assert first.comparison_id not in {a.comparison_id for a in nxt}
        with db.session() as s:
            reopened = undo_label(s, ann, label.id, lease_seconds=LEASE)
        assert (reopened.id, reopened.left_clip_id, reopened.right_clip_id) == (first.id, first.left_clip_id, first.right_clip_id)
        queue = ask(db, ann, seeded.experiment_id, n=3)
        assert queue[0].id == first.id
        assert done_counts(db)[first.comparison_id] == (0, True)
        again = answer(db, ann, first.id, "right")
        assert again.choice == "right" and again.id != label.id  # ids never reused (export since_id)
        assert_counts_consistent(db)


def test_repeat_is_idempotent_and_a_different_second_answer_is_refused(migrated_url):
    seeded = seed(migrated_url, 1)
    ann, _ = add_labeller(migrated_url, "ann")
    with opened(migrated_url) as db:
        a = ask(db, ann, seeded.experiment_id)[0]
        first = answer(db, ann, a.id, "left")
        with db.session() as s:
            same, created = submit_label(s, ann, a.id, "left", 5)
        assert same.id == first.id and not created
        with pytest.raises(Conflict, match="PUT"):
            answer(db, ann, a.id, "right")
        with db.read_session() as s:
            assert [(l.choice, l.response_ms) for l in s.scalars(select(Label))] == [("left", 900)]
        assert done_counts(db)[a.comparison_id] == (1, False)


def test_change_between_answer_and_skip_keeps_counts(migrated_url):
    seeded = seed(migrated_url, 1)
    ann, _ = add_labeller(migrated_url, "ann")
    bob, _ = add_labeller(migrated_url, "bob")
    with opened(migrated_url) as db:
        a = ask(db, ann, seeded.experiment_id)[0]
        label = answer(db, ann, a.id, "left")
        with db.session() as s:
            change_label(s, ann, label.id, "skip")
        assert done_counts(db)[a.comparison_id] == (0, True)
        b = ask(db, bob, seeded.experiment_id)[0]  # the skip freed the slot
        answer(db, bob, b.id, "right")
        with db.session() as s, pytest.raises(Conflict, match="skip stays"):
            change_label(s, ann, label.id, "left")  # the pair is full now
        with db.session() as s, pytest.raises(Conflict, match="skip stays"):
            undo_label(s, ann, label.id, lease_seconds=LEASE)
        assert_counts_consistent(db)
        assert done_counts(db)[a.comparison_id] == (1, False)


def test_paused_experiment_hands_out_nothing(migrated_url):
    seeded = seed(migrated_url, 2, status="paused")
    ann, _ = add_labeller(migrated_url, "ann")
    with opened(migrated_url) as db:
        assert ask(db, ann, seeded.experiment_id) == []


@pytest.mark.parametrize("n_labellers", [12])
def test_concurrent_labellers_never_share_a_single_label_pair(migrated_url, n_labellers):
    """12 threads, each its own labeller and sessions, ask at once and answer until nothing is left."""
    n_pairs = 40
    seeded = seed(migrated_url, n_pairs)
    labellers = [add_labeller(migrated_url, f"l{i}")[0] for i in range(n_labellers)]
    handed: list[tuple[int, int]] = []  # (comparison_id, labeller_id) for every lease handed out
    errors: list[BaseException] = []
    lock = threading.Lock()
    start = threading.Barrier(n_labellers)
    with opened(migrated_url) as db:

        def work(lid: int) -> None:
            try:
                start.wait()
                while True:
                    got = ask(db, lid, seeded.experiment_id, n=2)
                    if not got:
                        return
                    with lock:
                        handed.extend((a.comparison_id, lid) for a in got)
                    answer(db, lid, got[0].id)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(lid,)) for lid in labellers]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        holders: dict[int, set[int]] = {}
        for cid, lid in handed:
            holders.setdefault(cid, set()).add(lid)
        shared = {c: h for c, h in holders.items() if len(h) > 1}
        assert not shared, f"pairs handed to more than one labeller: {shared}"
        with db.read_session() as s:
            per_pair = Counter(s.scalars(select(Label.comparison_id)))
        assert sorted(per_pair) == sorted(seeded.comparison_ids)
        assert set(per_pair.values()) == {1}
        assert_counts_consistent(db)
