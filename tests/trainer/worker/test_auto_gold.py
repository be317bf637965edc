"""The worker's own gold pairs (``auto_gold_share``, trainer/worker/gold.py).

The rule on its own (an upright clip against one that falls in its first half, the
upright clip the answer), then through the worker's publish on a real SQLite file and a
fresh PostgreSQL database: the pairs are stored gold with that answer, a labeller's
answers on them are scored by it (app/quality.py), they survive the next round's
retirement, and with the setting at its default the worker makes none.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from app.assignment import next_assignments
from app.auth import create_labeller
from app.db import Database
from app.labelling import submit_label
from app.models import Comparison, Experiment
from app.quality import experiment_quality
from app.settings import Settings
from tests.trainer.worker.support import publish_segments
from trainer.types import Segment
from trainer.worker import ExperimentWorker
from trainer.worker.gold import fall_gold_pairs

STEPS = 20


def clips(kinds: str, rng: np.random.Generator) -> list[Segment]:
    """One synthetic clip per letter: ``u`` upright, ``e`` falls early (step 3), ``l`` falls
    late (step 15 of 20), ``d`` lying fallen from the start."""
    fell = {"u": None, "e": 3, "l": 15, "d": 0}
    segs = []
    for k in kinds:
        meta = {} if fell[k] is None else {"fell_at": fell[k]}
        segs.append(Segment.synthetic(rng, STEPS, **meta))
    return segs


def test_the_rule_pairs_an_upright_clip_with_an_early_fall_and_prefers_the_upright():
    rng = np.random.default_rng(0)
    segs = clips("uuuuleed", rng)  # 4 upright, 1 late fall, 2 early falls, 1 fallen from the start
    pairs = fall_gold_pairs(segs, 10, np.random.default_rng(1))
    # Each clip in at most one gold pair: as many pairs as the 3 falls allow.
    assert len(pairs) == 3
    used = [i for a, b, _ in pairs for i in (a, b)]
    assert len(used) == len(set(used))
    for a, b, better in pairs:
        up, down = (a, b) if better == a else (b, a)
        assert better in (a, b)
        assert "fell_at" not in segs[up].meta
        assert segs[down].meta["fell_at"] < STEPS // 2
    assert 4 not in used  # the late fall is never gold
    # The upright clip is not always shown on the same side.
    sides = {
        better == a
        for a, b, better in (p for seed in range(8) for p in fall_gold_pairs(segs, 3, np.random.default_rng(seed)))
    }
    assert sides == {True, False}


def test_the_rule_makes_nothing_without_both_kinds_and_honours_exclusions():
    rng = np.random.default_rng(0)
    assert fall_gold_pairs(clips("uuuu", rng), 5, rng) == []
    assert fall_gold_pairs(clips("eeld", rng), 5, rng) == []
    segs = clips("ue", rng)
    assert fall_gold_pairs(segs, 0, rng) == []
    assert fall_gold_pairs(segs, 5, rng, exclude={(1, 0)}) == []  # either order
    assert [(sorted((a, b)), u) for a, b, u in fall_gold_pairs(segs, 5, rng)] == [([0, 1], 0)]


@pytest.fixture
def worker_for(migrated_url: str, tmp_path: Path) -> Iterator:
    made: list[Database] = []

    def make(config: dict) -> tuple[ExperimentWorker, Database, int]:
        data_dir = tmp_path / "data"
        db = Database(Settings(data_dir=data_dir), url=migrated_url)
        made.append(db)
        with db.session() as s:
            exp = Experiment(name=f"auto-gold-{len(made)}", env_id="Hopper-v5", config=config)
            s.add(exp)
            s.flush()
            exp_id = exp.id
        return ExperimentWorker(db, exp_id, data_dir=data_dir, worker_id="test-gold"), db, exp_id

    yield make
    for db in made:
        db.dispose()


def publish(worker: ExperimentWorker, r: int, kinds: str, pairs: int) -> tuple[list[int], list[Segment], int]:
    segments = clips(kinds, np.random.default_rng([r, 5]))
    _, clip_ids, added = publish_segments(worker, r, segments, pairs)
    return clip_ids, segments, added


def gold_pairs(db: Database, exp_id: int) -> list[Comparison]:
    with db.read_session() as s:
        return list(s.scalars(select(Comparison).where(Comparison.experiment_id == exp_id, Comparison.is_gold)))


def test_the_worker_adds_its_gold_pairs_and_labellers_are_scored_by_them(worker_for):
    worker, db, exp_id = worker_for(
        {"auto_gold_share": 0.5, "query_strategy": "uniform", "max_backlog": 40, "gold_rate": 1.0}
    )
    clip_ids, segments, added = publish(worker, 0, "uuuuuueeee", pairs=8)
    assert added == 8
    gold = gold_pairs(db, exp_id)
    assert len(gold) == 4  # half of the 8 new pairs, and 4 early falls to pair
    fallen_at = {cid: seg.meta.get("fell_at") for cid, seg in zip(clip_ids, segments)}
    for c in gold:
        better = c.clip_a_id if c.gold_answer == "clip_a" else c.clip_b_id
        worse = c.clip_b_id if better == c.clip_a_id else c.clip_a_id
        assert fallen_at[better] is None and fallen_at[worse] == 3
    with db.read_session() as s:
        assert worker.pairs.open_pairs(s) == 8  # the backlog counts the round's own pairs only

    # One labeller answers everything they are handed: the upright clip on gold pairs
    # and on ordinary ones alike; all of their gold answers are scored right.
    with db.session() as s:
        lab, _ = create_labeller(s, "careful")
        lab_id = lab.id
    gold_ids = {c.id for c in gold}
    answered_gold = 0
    for _ in range(12):
        with db.session() as s:
            leases = next_assignments(s, lab_id, s.get(Experiment, exp_id), lease_seconds=60)
            if not leases:
                break
            lease = leases[0]
            comp = s.get(Comparison, lease.comparison_id)
            left = lease.left_clip_id
            pick_left = fallen_at[left] is None
            answered_gold += comp.id in gold_ids
        with db.session() as s:
            submit_label(s, lab_id, lease.id, "left" if pick_left else "right")
    assert answered_gold == 4
    with db.read_session() as s:
        row = next(q for q in experiment_quality(s, exp_id).labellers if q.labeller_id == lab_id)
    assert row.gold_answered == 4 and row.gold_correct == 4

    # The next round retires round 0's unstarted ordinary pairs, never its gold ones.
    publish(worker, 1, "uuuuuu", pairs=4)  # nothing falls: no new gold
    assert {c.id for c in gold_pairs(db, exp_id)} == gold_ids


def test_no_gold_of_its_own_by_default(worker_for):
    worker, db, exp_id = worker_for({"query_strategy": "uniform"})
    _, _, added = publish(worker, 0, "uuuuueeeee", pairs=8)
    assert added == 8
    assert gold_pairs(db, exp_id) == []


def test_a_gold_answer_must_be_one_of_the_pairs_clips(worker_for):
    worker, db, exp_id = worker_for({"query_strategy": "uniform"})
    clip_ids, _, _ = publish(worker, 0, "uuu", pairs=0)
    round_id = worker.clips.round_row(0)
    with pytest.raises(ValueError, match="not in the pair"):
        worker.pairs.insert_comparisons(
            round_id, [(clip_ids[0], clip_ids[1], 0.0)], gold={(clip_ids[0], clip_ids[1]): clip_ids[2]}
        )
    with db.read_session() as s:
        assert s.scalars(select(Comparison).where(Comparison.experiment_id == exp_id)).all() == []
