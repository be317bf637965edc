"""Labels weighted by who gave them: a labeller whose weight is 0 (flagged) is left out of
the reward fit, their labels kept in ``labels.csv`` with their labeller id, and a resumed
run weighs them the same way."""

from tests.trainer.loop.support import _config, _rows, stop_in_round_2

FLIPPER, GOOD = 7, 3


class _Crowd:
    """Every other label from a labeller who flips the teacher's answer."""

    def __init__(self, config, weights):
        from trainer.loop.sources import TeacherLabels

        self.inner = TeacherLabels(config)
        self.weights = weights

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        from dataclasses import replace

        flip = {"left": "right", "right": "left"}
        answers = self.inner.collect(r, segments, n, reward_model, rng)
        return [
            replace(a, labeller_id=FLIPPER, choice=flip.get(a.choice, a.choice)) if k % 2 else replace(a, labeller_id=GOOD)
            for k, a in enumerate(answers)
        ]

    def labeller_weights(self):
        return dict(self.weights)


def _fits(path):
    """Per round: the labels the last epoch trained and validated on."""
    return {row["round"]: int(row["n_train"]) + int(row["n_val"]) for row in _rows(path)}


def test_a_labeller_weighing_0_is_left_out_of_the_fit_and_a_resume_keeps_it_so(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file)
    Run(config, tmp_path / "all", log=lambda _: None, labels=_Crowd(config, {})).run()
    Run(config, tmp_path / "weighted", log=lambda _: None, labels=_Crowd(config, {FLIPPER: 0.0})).run()
    labels = _rows(tmp_path / "weighted" / "labels.csv")
    assert {row["labeller_id"] for row in labels} == {str(GOOD), str(FLIPPER)}
    usable = [row for row in labels if row["target"] != ""]
    by_round = {r: [row for row in usable if row["round"] == r] for r in ("1", "2")}
    flipped = {r: sum(row["labeller_id"] == str(FLIPPER) for row in rows) for r, rows in by_round.items()}
    assert all(flipped.values())
    everything = _fits(tmp_path / "all" / "reward_fit.csv")
    weighted = _fits(tmp_path / "weighted" / "reward_fit.csv")
    assert everything["1"] - weighted["1"] == flipped["1"]
    assert everything["2"] - weighted["2"] == flipped["1"] + flipped["2"]

    # Stopped as round 2 starts and resumed: round 1's labels come back from labels.csv with
    # their labeller, so round 2's fit leaves the flipper out just the same.
    resumed = tmp_path / "resumed"
    try:
        Run(config, resumed, log=stop_in_round_2, labels=_Crowd(config, {FLIPPER: 0.0})).run()
    except KeyboardInterrupt:
        pass
    Run(config, resumed, log=lambda _: None, labels=_Crowd(config, {FLIPPER: 0.0})).run()
    assert _fits(resumed / "reward_fit.csv") == weighted
    assert _rows(resumed / "labels.csv") == labels


def test_a_labels_file_of_an_older_version_keeps_its_columns(tmp_path):
    from trainer.loop.rundir import LABEL_FIELDS, append_csv

    old = [f for f in LABEL_FIELDS if f != "labeller_id"]
    path = tmp_path / "labels.csv"
    append_csv(path, old, [{"round": 1, "left": "a", "right": "b", "choice": "left"}])
    append_csv(path, LABEL_FIELDS, [{"round": 2, "left": "c", "right": "d", "choice": "right", "labeller_id": 4}])
    rows = _rows(path)
    assert list(rows[0]) == old and [r["left"] for r in rows] == ["a", "c"] and rows[1]["choice"] == "right"
