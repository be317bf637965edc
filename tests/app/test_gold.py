"""Gold pairs in the queue (app/assignment.py, app/gold.py, app/labelling.py), on SQLite and PostgreSQL."""

from __future__ import annotations

import random

import pytest
from sqlalchemy import select

from app.api.routes.queue import progress_of
from app.assignment import next_assignments
from app.gold import GoldError, experiment_gold_rate, mark_gold, unmark_gold
from app.labelling import submit_label, undo_label
from app.models import Comparison, Experiment, Label
from tests.app.api_support import add_labeller, opened, seed

LEASE = 600


def ask(db, labeller_id: int, experiment_id: int, *, gold_rate: float, n: int = 1, rng=None) -> list:
    with db.session() as s:
        exp = s.get(Experiment, experiment_id)
        return next_assignments(s, labeller_id, exp, n, lease_seconds=LEASE, rng=rng, gold_rate=gold_rate)


def answer(db, labeller_id: int, assignment_id: int, choice: str = "left") -> Label:
    with db.session() as s:
        return submit_label(s, labeller_id, assignment_id, choice, 900)[0]


def make_gold(db, comparison_id: int, better: str = "a") -> None:
    with db.session() as s:
        c = s.get(Comparison, comparison_id)
        mark_gold(s, c, c.clip_a_id if better == "a" else c.clip_b_id)


def test_every_labeller_gets_a_gold_pair_once_and_it_never_fills(migrated_url):
    seeded = seed(migrated_url, 6)
    gold = seeded.comparison_ids[0]
    people = [add_labeller(migrated_url, n)[0] for n in ("ann", "bob", "cat")]
    with opened(migrated_url) as db:
        make_gold(db, gold)
        for who in people:
            (first,) = ask(db, who, seeded.experiment_id, gold_rate=1.0)
            assert first.comparison_id == gold  # rate 1: the gold pair first, labels_wanted 1 or not
            answer(db, who, first.id, "left")
            seen = []
            while got := ask(db, who, seeded.experiment_id, gold_rate=1.0):
                seen.append(got[0].comparison_id)
                answer(db, who, got[0].id)
                if len(seen) == 2:
                    break
            assert gold not in seen  # once each
        with db.read_session() as s:
            c = s.get(Comparison, gold)
            assert (c.labels_done, c.needs_labels, c.is_gold, c.gold_answer) == (3, True, True, "clip_a")
            labels = s.scalars(select(Label).where(Label.comparison_id == gold)).all()
        assert sorted(label.labeller_id for label in labels) == sorted(people)


def test_no_gold_without_ordinary_work_and_remaining_counts_ordinary_pairs(migrated_url):
    seeded = seed(migrated_url, 3)
    golds = seeded.comparison_ids[:2]
    ann, _ = add_labeller(migrated_url, "ann")
    with opened(migrated_url) as db:
        for g in golds:
            make_gold(db, g)
        with db.read_session() as s:
            assert progress_of(s, ann, seeded.experiment_id).queue_remaining == 1  # gold not counted
        (first,) = ask(db, ann, seeded.experiment_id, gold_rate=1.0)
        assert first.comparison_id in golds
        with db.read_session() as s:
            assert progress_of(s, ann, seeded.experiment_id).queue_remaining == 2  # own gold lease counts
        answer(db, ann, first.id)
        (second,) = ask(db, ann, seeded.experiment_id, gold_rate=0.0)
        assert second.comparison_id == seeded.comparison_ids[2]  # rate 0: the ordinary pair
        answer(db, ann, second.id)
        # One gold pair is left unanswered, but no ordinary pair: nothing, and nothing remains.
        assert ask(db, ann, seeded.experiment_id, gold_rate=1.0) == []
        with db.read_session() as s:
            assert progress_of(s, ann, seeded.experiment_id).queue_remaining == 0


def test_gold_is_mixed_in_at_about_the_rate(migrated_url):
    seeded = seed(migrated_url, 120)
    golds = set(seeded.comparison_ids[:40])
    ann, _ = add_labeller(migrated_url, "ann")
    rng = random.Random(3)
    with opened(migrated_url) as db:
        with db.session() as s:
            for c in s.scalars(select(Comparison).where(Comparison.id.in_(golds))):
                mark_gold(s, c, None, equal=True)
        handed = []
        while got := ask(db, ann, seeded.experiment_id, gold_rate=0.25, n=5, rng=rng):
            handed += [a.comparison_id for a in got]
            for a in got:
                answer(db, ann, a.id, "equal")
    assert len(handed) == len(set(handed))  # nothing twice
    assert set(seeded.comparison_ids) - golds <= set(handed)  # every ordinary pair, then nothing
    n_gold = sum(c in golds for c in handed)
    # Each slot is gold with probability 0.25 (14 of 94 with this seed; binomial sd 4.2),
    # and the 26 gold pairs left when the ordinary ones ran out were not handed out.
    assert 0.1 <= n_gold / len(handed) <= 0.4 and n_gold < len(golds), n_gold


def test_undo_and_skip_on_gold_and_unmarking_keeps_labels(migrated_url):
    seeded = seed(migrated_url, 2)
    gold = seeded.comparison_ids[0]
    ann, _ = add_labeller(migrated_url, "ann")
    bob, _ = add_labeller(migrated_url, "bob")
    with opened(migrated_url) as db:
        make_gold(db, gold, "b")
        (a,) = ask(db, ann, seeded.experiment_id, gold_rate=1.0)
        label = answer(db, ann, a.id, "skip")
        with db.session() as s:  # a skip on a gold pair can always be taken back: it has no slots
            undo_label(s, ann, label.id, lease_seconds=LEASE)
        answer(db, ann, a.id, "right")
        (b,) = ask(db, bob, seeded.experiment_id, gold_rate=1.0)
        assert b.comparison_id == gold
        answer(db, bob, b.id, "left")
        with db.session() as s:
            unmark_gold(s, s.get(Comparison, gold))
        with db.read_session() as s:
            c = s.get(Comparison, gold)
            # Two answers on a pair wanting one: an ordinary pair again, and full.
            assert (c.is_gold, c.gold_answer, c.labels_done, c.needs_labels) == (False, None, 2, False)
            assert len(s.scalars(select(Label).where(Label.comparison_id == gold)).all()) == 2
        with db.session() as s:
            c = s.get(Comparison, gold)
            with pytest.raises(GoldError, match="is not in comparison"):
                mark_gold(s, c, 999_999)
            with pytest.raises(GoldError, match="not both"):
                mark_gold(s, c, c.clip_a_id, equal=True)
            mark_gold(s, c, None, equal=True)
        with db.read_session() as s:
            c = s.get(Comparison, gold)
            assert (c.is_gold, c.gold_answer, c.needs_labels) == (True, "equal", True)


def test_gold_rate_is_an_experiment_setting():
    assert experiment_gold_rate(Experiment(env_id="Hopper-v5", config={})) == 0.1
    assert experiment_gold_rate(Experiment(env_id="Hopper-v5", config={"gold_rate": 0.3})) == 0.3


def test_concurrent_labellers_with_gold_never_share_an_ordinary_pair(migrated_url):
    """8 threads ask at once with half their pairs drawn gold: no error, each ordinary pair
    labelled exactly once, each gold pair at most once per labeller."""
    import threading

    seeded = seed(migrated_url, 36)
    golds = set(seeded.comparison_ids[:6])
    people = [add_labeller(migrated_url, f"l{i}")[0] for i in range(8)]
    errors: list[BaseException] = []
    start = threading.Barrier(len(people))
    with opened(migrated_url) as db:
        for g in golds:
            make_gold(db, g)

        def work(lid: int) -> None:
            try:
                start.wait()
                while got := ask(db, lid, seeded.experiment_id, gold_rate=0.5, n=2):
                    answer(db, lid, got[0].id)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(lid,)) for lid in people]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        with db.read_session() as s:
            rows = s.execute(select(Label.comparison_id, Label.labeller_id)).all()
    ordinary = [cid for cid, _ in rows if cid not in golds]
    assert sorted(ordinary) == sorted(set(seeded.comparison_ids) - golds)  # each exactly once
    gold_rows = [(cid, lid) for cid, lid in rows if cid in golds]
    assert len(gold_rows) == len(set(gold_rows)) and gold_rows  # some gold answered, none twice by one labeller
