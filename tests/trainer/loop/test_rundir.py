"""A run directory resumes (``trainer.loop.rundir``): after its last complete round,
with the same settings (a setting added since at its neutral value counts as the same),
and refuses other settings, naming them."""

import pytest

from tests.trainer.loop.support import _config, _rows, stop_in_round_2
from trainer.run import run


def test_an_interrupted_run_resumes_from_its_last_round(demos_file, tmp_path):
    out = tmp_path / "run"

    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file), out, log=stop_in_round_2)
    assert [r["round"] for r in _rows(out / "metrics.csv")] == ["0", "1"]
    lines = []
    run(_config(demos_file), out, log=lines.append)
    assert lines[0] == f"resuming {out} after round 1"
    rows = _rows(out / "metrics.csv")
    assert [r["round"] for r in rows] == ["0", "1", "2"]
    assert len(_rows(out / "labels.csv")) == 16
    assert float(rows[2]["wall_time_s"]) > float(rows[1]["wall_time_s"])
    # Other settings in the same directory are refused, naming what differs.
    with pytest.raises(RuntimeError, match="labels"):
        run(_config(demos_file, labels=32), out)


def test_a_run_from_before_a_setting_existed_still_resumes(demos_file, tmp_path):
    import json

    out = tmp_path / "old"

    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file), out, log=stop_in_round_2)
    saved = json.loads((out / "config.json").read_text())
    del saved["slight_preference_target"]  # as written before the setting existed
    (out / "config.json").write_text(json.dumps(saved))
    lines = []
    run(_config(demos_file), out, log=lines.append)
    assert lines[0].startswith("resuming")
    with pytest.raises(RuntimeError, match="slight_preference_target"):
        run(_config(demos_file, slight_preference_target=0.6), out)


def test_preflab_run_until_a_round_stops_there_and_the_same_command_continues(demos_file, tmp_path):
    """`--until-round 1`: a cheap look at the first rounds (no pick, the run is not over);
    the same command without it continues after round 1, to the same numbers as a run
    that never stopped."""
    from typer.testing import CliRunner

    from preflab.cli import app
    from tests.trainer.loop.support import TINY

    def preflab_run(out, *extra):
        args = ["run", "--out", str(out), "--demos", str(demos_file), "--seed", "3", *TINY, *extra]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        return result.output

    early = preflab_run(tmp_path / "a", "--until-round", "1")
    assert "stopped after round 1 of 2" in early
    assert [r["round"] for r in _rows(tmp_path / "a" / "metrics.csv")] == ["0", "1"]
    assert not (tmp_path / "a" / "selection.json").exists()  # nothing picked from half a run
    assert "resuming" in preflab_run(tmp_path / "a")
    preflab_run(tmp_path / "b")

    def results(out):
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in _rows(out / "metrics.csv")]

    assert results(tmp_path / "a") == results(tmp_path / "b")
    assert (tmp_path / "a" / "selection.json").exists()
