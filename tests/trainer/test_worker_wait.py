"""The wait stage: how many labels the worker waits for before it refits and runs PPO.

``first_round_labels`` makes the first refit, the one fitted on the cloned policy's
clips, wait for more labels than ``labels_per_round``; later rounds wait for
``labels_per_round`` as before. On Hopper-v5 the first waits for at least 25 unless told
otherwise, or for every pair its clips make where they make fewer. Checked against a real database with labels submitted
through the app's own rule (``app.labelling.submit_label``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from app.auth import create_labeller
from app.db import Database
from app.labelling import submit_label
from app.models import Experiment
from app.settings import Settings
from tests.trainer.test_publish_order import claim, publish_round
from trainer.worker import ExperimentWorker, WorkerConfig


def _worker(url: str, data_dir: Path, **config: int) -> tuple[ExperimentWorker, Database, int, int]:
    db = Database(Settings(data_dir=data_dir), url=url)
    with db.session() as s:
        exp = Experiment(name="wait", env_id="Hopper-v5", config={"query_strategy": "uniform", "max_backlog": 30,
                                                                  "pairs_per_round": 30, **config})  # fmt: skip
        s.add(exp)
        s.flush()
        exp_id = exp.id
        labeller = create_labeller(s, "lab")[0].id
    return ExperimentWorker(db, exp_id, data_dir=data_dir, worker_id="test-wait"), db, exp_id, labeller


def _label_one(db: Database, exp_id: int, labeller: int) -> None:
    lease = claim(db, exp_id, labeller)
    with db.session() as s:
        submit_label(s, labeller, lease.id, "left")


def _waits_until(worker: ExperimentWorker, db: Database, exp_id: int, labeller: int, r: int, cursor: int) -> int:
    """Labels submitted one at a time until the wait stage of round ``r`` lets go."""
    state = {"stage": "wait", "round": r, "label_cursor": cursor, "wait_started": None}
    for n in range(1, 40):
        _label_one(db, exp_id, labeller)
        if worker.stage_wait(state):
            assert state["stage"] == "fit"
            return n
    raise AssertionError("the wait stage never let go")


@pytest.mark.parametrize(
    ("config", "clips", "pairs", "first"),
    [
        ({"first_round_labels": 7}, 6, 12, 7),
        ({"first_round_labels": 0}, 6, 12, 3),  # told 0: labels_per_round, as every later round
        ({}, 8, 28, 25),  # unset on Hopper: at least 25
        ({}, 6, 15, 15),  # ... but never more than the clips' 15 pairs: 25 could never come
    ],
    ids=["told-7", "told-0", "hopper-25", "hopper-every-pair"],
)
def test_the_first_refit_waits_for_its_labels_then_each_round_for_labels_per_round(
    migrated_url, tmp_path, config, clips, pairs, first
):
    worker, db, exp_id, labeller = _worker(migrated_url, tmp_path / "data", labels_per_round=3, **config)
    try:
        publish_round(worker, 0, clips=clips, pairs=pairs)
        assert _waits_until(worker, db, exp_id, labeller, r=0, cursor=0) == first
        top = worker.usable_labels_after(0)[1]
        publish_round(worker, 1)
        assert _waits_until(worker, db, exp_id, labeller, r=1, cursor=top) == 3
    finally:
        db.dispose()


def test_a_negative_first_round_labels_is_refused():
    with pytest.raises(ValueError, match="first_round_labels"):
        WorkerConfig.from_experiment({"first_round_labels": -1})
