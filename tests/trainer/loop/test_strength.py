"""How much better, in the learning loop: a "slightly" label is a soft target
(``slight_preference_target``) in what the reward model fits, ``labels.csv`` keeps each
label's strength and target, and a resumed run refits on the same targets."""

from dataclasses import replace

import numpy as np
import pytest

from tests.trainer.loop.support import _config, _rows, stop_in_round_2

SLIGHT = {"left": 0.75, "right": 0.25}
MUCH = {"left": 1.0, "right": 0.0}


class _Strong:
    """The teacher's answers, each left/right one said "much" or (every other) "slightly"."""

    def __init__(self, config, strengths=True):
        from trainer.loop.sources import TeacherLabels

        self.inner = TeacherLabels(config)
        self.strengths = strengths

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        answers = self.inner.collect(r, segments, n, reward_model, rng)
        if not self.strengths:
            return answers
        return [
            replace(a, strength="slightly" if k % 2 else "much") if a.choice in SLIGHT else a
            for k, a in enumerate(answers)
        ]


def test_slightly_is_the_soft_target_and_an_older_labels_file_keeps_its_targets(tmp_path):
    from trainer.loop.labelled import LabelledData
    from trainer.loop.sources import Answer
    from trainer.types import Segment

    rng = np.random.default_rng(0)
    segs = [Segment.synthetic(rng, 10, round=1, start=i * 10) for i in range(4)]
    names = [f"r001_{i:03d}.npz" for i in range(4)]
    data = LabelledData(slight_target=0.9)
    answers = [
        Answer(names[0], names[1], "left", segs[0], segs[1], strength="slightly"),
        Answer(names[2], names[3], "right", segs[2], segs[3], strength="slightly"),
        Answer(names[0], names[2], "left", segs[0], segs[2], strength="much"),
        Answer(names[1], names[3], "right", segs[1], segs[3]),  # not said: a plain "right"
        Answer(names[0], names[3], "equal", segs[0], segs[3]),
    ]
    rows = data.add_answers(1, answers, rng, 0.0, tmp_path)
    assert [p[2] for p in data.prefs] == pytest.approx([0.9, 0.1, 1.0, 0.0, 0.5])
    assert [(r["strength"], r["target"]) for r in rows] == [
        ("slightly", 0.9), ("slightly", pytest.approx(0.1)), ("much", 1.0), ("", 0.0), ("", 0.5)]
    assert data.copy().slight_target == 0.9

    # A labels.csv begun before strengths were recorded has no strength column: the target
    # it wrote is what the label is refitted on.
    old = LabelledData()
    old.add_row({"round": "1", "left": names[0], "right": names[1], "choice": "left", "target": "0.75",
                 "is_val": "0"}, tmp_path)
    old.add_row({"round": "1", "left": names[2], "right": names[3], "choice": "skip", "target": "", "is_val": "0"},
                tmp_path)
    assert old.prefs == [(0, 1, 0.75)] and old.n_labels == 2


def test_a_run_fits_slightly_labels_as_soft_targets_and_a_resume_refits_on_the_same(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file)
    Run(config, tmp_path / "plain", log=lambda _: None, labels=_Strong(config, strengths=False)).run()
    Run(config, tmp_path / "strong", log=lambda _: None, labels=_Strong(config)).run()
    labels = _rows(tmp_path / "strong" / "labels.csv")
    said = [row for row in labels if row["choice"] in SLIGHT]
    assert {row["strength"] for row in said} == {"much", "slightly"}
    for row in said:
        want = (SLIGHT if row["strength"] == "slightly" else MUCH)[row["choice"]]
        assert float(row["target"]) == want, row
    assert all(row["strength"] == "" for row in labels if row["choice"] not in SLIGHT)

    # Round 1 saw the same answers (the same pairs from the same draws): only the targets
    # differ, and the fit shows it.
    fit_plain = [r for r in _rows(tmp_path / "plain" / "reward_fit.csv") if r["round"] == "1"]
    fit_strong = [r for r in _rows(tmp_path / "strong" / "reward_fit.csv") if r["round"] == "1"]
    assert [r["n_train"] for r in fit_plain] == [r["n_train"] for r in fit_strong]
    assert fit_plain != fit_strong
    plain_rows = _rows(tmp_path / "plain" / "labels.csv")
    assert [(r["left"], r["right"], r["choice"]) for r in plain_rows if r["round"] == "1"] == [
        (r["left"], r["right"], r["choice"]) for r in labels if r["round"] == "1"]
    assert all(r["strength"] == "" and r["target"] in ("", "0.0", "0.5", "1.0") for r in plain_rows)

    # Stopped as round 2 starts and resumed: round 1's labels come back from labels.csv with
    # their strengths, and every fit after is the uninterrupted run's.
    resumed = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        Run(config, resumed, log=stop_in_round_2, labels=_Strong(config)).run()
    Run(config, resumed, log=lambda _: None, labels=_Strong(config)).run()
    assert _rows(resumed / "labels.csv") == labels
    assert _rows(resumed / "reward_fit.csv") == _rows(tmp_path / "strong" / "reward_fit.csv")
