"""The worker's label source reads each label's strength (how much better) from the
database, so the loop fits a "slightly" label as a soft target; on a real SQLite file and a
fresh PostgreSQL database, with answers given through the server's own rule
(``app.labelling.submit_label``)."""

from __future__ import annotations

import numpy as np
from sqlalchemy import func, select

from app.labelling import submit_label
from app.models import Experiment, Label
from tests.trainer.worker.test_publish_order import claim, publish_round, setup  # noqa: F401 (the fixture)
from trainer.loop.labelled import LabelledData


def test_the_database_source_gives_the_loop_each_labels_strength(setup):  # noqa: F811
    with setup.app_db.session() as s:
        exp = s.get(Experiment, setup.exp_id)
        exp.config = {**exp.config, "preference_strength": True}
    publish_round(setup.worker, 1, pairs=4)
    said = [("left", "slightly"), ("right", "much"), ("right", None), ("equal", None)]
    for choice, strength in said:
        lease = claim(setup.app_db, setup.exp_id, setup.labellers[0])
        with setup.app_db.session() as s:
            submit_label(s, setup.labellers[0], lease.id, choice, strength=strength)
    with setup.db.read_session() as s:
        top = s.scalar(select(func.max(Label.id)))
    answers = setup.worker.labels._answers(0, top)
    assert [(a.choice, a.strength, a.labeller_id) for a in answers] == [(c, st, setup.labellers[0]) for c, st in said]

    data = LabelledData(slight_target=0.8)
    data.add_answers(1, answers, np.random.default_rng(0), 0.0, setup.worker.files.root / "segments")
    assert [p[2] for p in data.prefs] == [0.8, 0.0, 0.0, 0.5]
