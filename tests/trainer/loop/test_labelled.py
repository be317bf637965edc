"""The labels a run takes (``trainer.loop.labelled``): the budget spread over rounds,
a round's quota (labels past one come off the next), the first round's share up front,
and the automatic demo pairs, which are not labels."""

import json
import re

import pytest
from typer.testing import CliRunner

from app.contract.budget import labels_schedule
from app.contract.settings import LearningSettings as RunConfig
from preflab.cli import app
from tests.trainer.loop.support import _config, _rows
from trainer.run import run


def test_labels_are_spread_over_rounds():
    assert labels_schedule(500, 10) == [50] * 10
    assert labels_schedule(11, 3) == [4, 4, 3]
    # A share asked for up front: round 1 gets it, the later rounds split the rest.
    assert labels_schedule(100, 10, 0.25) == [25] + [9, 9, 9] + [8] * 6
    assert labels_schedule(500, 10, 0.25) == [125] + [42] * 6 + [41] * 3
    # Never fewer in round 1 than an even split would give it.
    assert labels_schedule(100, 10, 0.01) == [10] * 10


class _TwoAtOnce:
    """Labels as two labellers answering at once give them: round 1 gets 3 more than it
    asked for (its quota was passed while the last answers were in flight)."""

    def __init__(self, config):
        from trainer.loop.sources import TeacherLabels

        self.inner = TeacherLabels(config)
        self.asked: list[int] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        self.asked.append(n)
        return self.inner.collect(r, segments, n + 3 if r == 1 else n, reward_model, rng)


def test_labels_beyond_a_rounds_quota_come_off_the_next_rounds_so_the_budget_holds(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file, labels=16, rounds=2)
    source = _TwoAtOnce(config)
    Run(config, tmp_path / "over", log=lambda _: None, labels=source).run()
    assert source.asked == [8, 5]
    assert len(_rows(tmp_path / "over" / "labels.csv")) == 16
    assert [r["labels"] for r in _rows(tmp_path / "over" / "metrics.csv")] == ["0", "11", "16"]


def test_a_run_asks_for_the_first_rounds_share_of_labels_up_front(demos_file, tmp_path):
    out = tmp_path / "front"
    run(_config(demos_file, first_round_labels=0.75), out)
    per_round = [r["round"] for r in _rows(out / "labels.csv")]
    assert per_round.count("1") == 12 and per_round.count("2") == 4
    assert [r["labels"] for r in _rows(out / "metrics.csv")] == ["0", "12", "16"]
    # A share that leaves a later round without a label is refused before anything runs.
    with pytest.raises(ValueError, match="later rounds"):
        RunConfig(labels=10, rounds=10, first_round_labels=0.25)
    with pytest.raises(ValueError, match="first_round_labels"):
        RunConfig(first_round_labels=1.0)
    # `preflab run --set first_round_labels=…` saves the share; one that starves later
    # rounds is refused with exit 2 and writes nothing.
    told = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "cli"), "--method", "bc_only", "--set", "bc_updates=5",
                                    "--set", "eval_episodes=1", "--set", "first_round_labels=0.3"])  # fmt: skip
    assert told.exit_code == 0, told.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["first_round_labels"] == 0.3
    starved = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "starved"), "--labels", "10",
                                       "--set", "first_round_labels=0.3"])  # fmt: skip
    flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", starved.output).split())  # typer's error box, flattened
    assert starved.exit_code == 2 and "for the 9 later rounds" in flat and not (tmp_path / "starved").exists()
