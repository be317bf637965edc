"""The loop as a whole (``trainer.run.Run``): ``preflab run`` writes a run directory
round by round, the methods, and bad settings explained."""

from typer.testing import CliRunner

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
