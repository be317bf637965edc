"""The loop as a whole (``trainer.run.Run``): ``preflab run`` writes a run directory
round by round, the methods, bad settings explained, and the rollback between rounds."""

import pytest
from typer.testing import CliRunner

from app.contract.settings import LearningSettings as RunConfig
from preflab.cli import app
from tests.trainer.loop.support import TINY, _config, _rows
from trainer.loop.rundir import METRIC_FIELDS
from trainer.run import run


def test_preflab_run_writes_metrics_per_round(demos_file, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--out", str(out), "--demos", str(demos_file), *TINY])
    assert result.exit_code == 0, result.output
    rows = _rows(out / "metrics.csv")
    assert list(rows[0]) == METRIC_FIELDS
    assert [r["round"] for r in rows] == ["0", "1", "2"]
    assert [int(r["labels"]) for r in rows] == [0, 8, 16]
    assert int(rows[1]["env_steps"]) > 0 and int(rows[2]["env_steps"]) > int(rows[1]["env_steps"])
    assert all(r["true_return_mean"] for r in rows)
    assert rows[2]["return_corr"] and rows[2]["train_loss"]
    labels = _rows(out / "labels.csv")
    assert len(labels) == 16 and {r["choice"] for r in labels} <= {"left", "right", "equal"}
    assert all((out / "segments" / r["left"]).exists() for r in labels)
    for r in (1, 2):
        ckpt = out / "checkpoints" / f"round_{r:03d}"
        assert (ckpt / "policy.zip").exists() and (ckpt / "reward_model" / "reward_model.pt").exists()
    assert (out / "checkpoints" / "round_000" / "bc_loss.csv").exists()
    # A second start with the same settings finds the run complete and adds nothing.
    again = CliRunner().invoke(app, ["run", "--out", str(out), "--demos", str(demos_file), *TINY])
    assert again.exit_code == 0, again.output
    assert len(_rows(out / "metrics.csv")) == 3


def test_bc_only_evaluates_the_cloned_policy_once(demos_file, tmp_path):
    run(_config(demos_file, method="bc_only"), tmp_path / "bc")
    rows = _rows(tmp_path / "bc" / "metrics.csv")
    assert len(rows) == 1 and rows[0]["method"] == "bc_only" and rows[0]["env_steps"] == "0"


def test_bad_settings_are_explained(demos_file, tmp_path):
    runner = CliRunner(env={"COLUMNS": "400"})  # no line wrapping inside the error box
    bad_teacher = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(demos_file), "--teacher", "guru"])
    assert bad_teacher.exit_code != 0 and "oracle" in bad_teacher.output
    bad_method = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(demos_file), "--method", "magic"])
    assert bad_method.exit_code != 0 and "bc_pref" in bad_method.output
    no_file = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(tmp_path / "none.npz")])
    assert no_file.exit_code != 0 and "does not exist" in no_file.output


def _segment(true_return: float, r: int):
    import numpy as np

    from trainer.types import Segment

    n = 10
    return Segment(np.zeros((n, 11)), np.zeros((n, 3)), np.full(n, true_return / n), np.zeros((n, 6)),
                   np.zeros((n, 6)), "Hopper-v5", meta={"round": r})  # fmt: skip


class _TrueReturnModel:
    """A stand-in reward model that scores a segment by its true return."""

    def predicted_returns(self, segments):
        import numpy as np

        return np.array([s.true_return for s in segments])


@pytest.mark.parametrize("newer,older,rolled_back", [(5.0, 50.0, True), (50.0, 49.0, False)])
def test_rollback_continues_from_the_previous_policy_when_the_new_one_scores_clearly_worse(
    tmp_path, newer, older, rolled_back
):
    import numpy as np
    import torch

    from trainer.loop.labelled import LabelledData
    from trainer.ppo import PPOConfig, new_bundle
    from trainer.run import Run

    config = RunConfig(env_id="Hopper-v5", rollback=True, n_envs=2, ppo_n_steps=256)
    run_ = Run(config, tmp_path / "run", log=lambda line: None)
    ppo = PPOConfig(n_envs=2, n_steps=256)
    older_policy = new_bundle("Hopper-v5", seed=1, config=ppo)
    older_policy.save(run_.ckpt_dir / "round_001")  # the policy round 2's segments came from
    current = new_bundle("Hopper-v5", seed=2, config=ppo)  # after round 2: round 3's segments
    current.model.num_timesteps = 200_000
    data = LabelledData()
    rng = np.random.default_rng(0)
    for r, base in ((2, older), (3, newer)):
        segs = [_segment(base + float(rng.normal()), r) for _ in range(8)]
        data.add_round(r, segs, [(0, 1), (2, 3), (4, 5), (6, 7)], ["left"] * 4, rng, 0.0, run_.segments_dir)
    out = run_._maybe_roll_back(3, current, _TrueReturnModel(), data)
    want = older_policy if rolled_back else current
    for p, q in zip(out.model.policy.parameters(), want.model.policy.parameters()):
        assert torch.equal(p, q)
    assert out.model.num_timesteps == 200_000  # the discarded round's steps still count
    decision = _rows(tmp_path / "run" / "rollbacks.csv")[-1]
    assert decision["round"] == "3" and decision["rolled_back"] == str(int(rolled_back))
    older_policy.close()
    out.close()


def test_a_run_with_rollback_decides_every_round_from_the_third(demos_file, tmp_path):
    run(_config(demos_file, rounds=3, labels=24, rollback=True), tmp_path / "rb")
    decisions = _rows(tmp_path / "rb" / "rollbacks.csv")
    assert [d["round"] for d in decisions] == ["3"]
    rows = _rows(tmp_path / "rb" / "metrics.csv")
    assert [r["round"] for r in rows] == ["0", "1", "2", "3"]
    assert int(rows[3]["env_steps"]) > int(rows[2]["env_steps"])  # steps keep counting either way
