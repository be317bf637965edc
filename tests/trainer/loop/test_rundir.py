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
    del saved["demo_prefs"]  # as written before the setting existed
    (out / "config.json").write_text(json.dumps(saved))
    lines = []
    run(_config(demos_file), out, log=lines.append)
    assert lines[0].startswith("resuming")
    with pytest.raises(RuntimeError, match="demo_prefs"):
        run(_config(demos_file, demo_prefs=2), out)
