"""The report (``trainer.bench.report``, ``preflab bench report``): methods it does not
know, one report per env linked from Hopper's, the summary table and the unfinished list."""

from __future__ import annotations

import json
from dataclasses import asdict

from typer.testing import CliRunner

from preflab.cli import app
from trainer.bench.aggregate import GridData
from trainer.bench.grid import Cell, GridSpec
from trainer.bench.report import _missing_lines, _summary_table, write_report
from trainer.bench.targets import target_checks


def test_the_report_leaves_out_methods_this_version_does_not_know(tmp_path):
    """A `bench paper` started before another one added a method to the same directory
    writes its report at the end: the method it does not know is left out, not a crash."""
    out = tmp_path / "grid"
    out.mkdir()
    spec = asdict(GridSpec(methods=("bc_only", "bc_pref+from-a-newer-preflab"), regimes=("few",), teachers=("oracle",),
                           seeds=(0,), sweep=(), steps=2048, rounds=2, eval_episodes=1))  # fmt: skip
    (out / "grid.json").write_text(json.dumps(spec))
    doc = write_report(out, out / "results.md").read_text()
    assert "Cells finished: 0 of 1" in doc
    assert "from-a-newer-preflab" not in doc
    assert json.loads((out / "grid.json").read_text())["methods"] == ["bc_only", "bc_pref+from-a-newer-preflab"]


def test_bench_report_writes_each_envs_report_and_links_them_from_the_hopper_one(tmp_path, monkeypatch):
    """`preflab bench report` with no --out: Hopper's grid to docs/results.md, a Humanoid grid
    beside it to docs/results-humanoid-v5.md, and a Humanoid section in docs/results.md."""
    monkeypatch.chdir(tmp_path)
    grids = (("Hopper-v5", "paper", 3000.0, 2048), ("Humanoid-v5", "paper-humanoid-v5", 5100.0, 2048),
             ("Humanoid-v5", "paper-humanoid-v5-long", 5100.0, 4096))  # fmt: skip
    for env_id, name, expert, steps in grids:
        root = tmp_path / "benchmarks" / "results" / name
        root.mkdir(parents=True)
        spec = GridSpec(env_id=env_id, methods=("bc_only",), regimes=("few",), teachers=("oracle",), seeds=(0,),
                        sweep=(), steps=steps, rounds=2, eval_episodes=1)  # fmt: skip
        (root / "grid.json").write_text(json.dumps(asdict(spec)))
        (root / "reference.json").write_text(json.dumps(
            {"env_id": env_id, "eval_episodes": 1, "expert_return": expert, "random_return": 10.0}))  # fmt: skip
    result = CliRunner().invoke(app, ["bench", "report"])
    assert result.exit_code == 0, result.output
    hopper = (tmp_path / "docs" / "results.md").read_text()
    # The machine-readable summary lands beside the grids it read, not in the repo this runs from.
    headline = json.loads((tmp_path / "benchmarks" / "headline.json").read_text())
    assert {r["env"] for r in headline["rows"]} <= {"Hopper-v5", "Humanoid-v5"} and "generated" in headline
    humanoid = (tmp_path / "docs" / "results-humanoid-v5.md").read_text()
    assert "Env Hopper-v5" in hopper and "R_expert = 3000.0" in hopper
    assert "Env Humanoid-v5" in humanoid and "R_expert = 5100.0" in humanoid and "Env Hopper-v5" not in humanoid
    section = hopper[hopper.index("## Humanoid-v5, 2,048 PPO steps"):]
    assert "[results-humanoid-v5.md](results-humanoid-v5.md)" in section and "R_expert = 5100.0" in section
    # A second Humanoid grid (another budget) gets its own report and section; neither overwrites the other.
    long = (tmp_path / "docs" / "results-humanoid-v5-long.md").read_text()
    assert "paper-humanoid-v5-long" in long and "4,096 PPO env steps" in long and "4,096" not in humanoid
    assert "[results-humanoid-v5-long.md](results-humanoid-v5-long.md)" in hopper[hopper.index("## Humanoid-v5, 4,096"):]
    # One grid asked for by --out gets its env's report.
    one = CliRunner().invoke(app, ["bench", "report", "--out", "benchmarks/results/paper-humanoid-v5"])
    assert one.exit_code == 0 and "results-humanoid-v5.md" in one.output
    other = CliRunner().invoke(app, ["bench", "report", "--out", "benchmarks/results/paper-humanoid-v5-long"])
    assert other.exit_code == 0 and "docs/results-humanoid-v5-long.md" in other.output


def test_the_summary_table_shows_the_late_mean_and_the_pick_by_ppos_reward():
    """The summary's "late" column (each seed's mean over the last half of its rounds), and
    the pick by PPO's reward with how many seeds made it, in the table and the targets."""
    summary = {"method": "bc_pref", "regime": "few", "teacher": "oracle", "label_budget": 500, "seeds": 2,
               "start_norm_mean": 0.1, "final_norm_mean": 0.4, "final_norm_std": 0.2, "late_norm_mean": 0.62,
               "best_norm_mean": 0.8, "worst_vs_start_mean": 1.0, "labels_to_0.8": 100, "reached_0.8": "1/2",
               "final_corr_mean": None, "selected_norm_mean": None, "cpu_time_s_mean": None, "rounds_below_start_mean": 0.0,
               "rounds_done": 10, "wall_time_s_mean": None}  # fmt: skip
    table = _summary_table(GridData(GridSpec(methods=("bc_pref",)), {}, [], [summary], {}, {}))
    header, _, line = table.splitlines()[:3]
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert line.strip("|").split("|")[cols.index("late")].strip() == "0.62"
    assert line.strip("|").split("|")[cols.index("picked by PPO's reward")].strip() == "–"
    # The pick by PPO's reward, where some seeds made it: the table and the targets say how many.
    some = dict(summary, selected_norm_mean=0.7, selected_rounds="10 10", ppo_picked_norm_mean=0.95,
                ppo_picked_seeds=1, ppo_picked_rounds="8")  # fmt: skip
    data = GridData(GridSpec(methods=("bc_pref",)), {}, [], [some], {}, {})
    line = _summary_table(data).splitlines()[2]
    assert line.strip("|").split("|")[cols.index("picked by PPO's reward")].strip() == "0.95 (1 of 2 seeds)"
    checks = {t: (m, v) for t, m, v in target_checks(data)}
    assert checks["… the pick scored by the reward PPO trained on (the low fallen reward after a fall)"] == (
        "0.95 (rounds 8, over 1 of 2 seeds)", "**met**")  # fmt: skip


def test_the_reports_unfinished_list_names_each_setting_once_with_its_missing_seeds():
    missing = [
        Cell("Hopper-v5", "bc_pref", "few", "oracle", 500, 1),
        Cell("Hopper-v5", "pref_only", "none", "oracle", 500, 1),
        Cell("Hopper-v5", "bc_pref", "few", "oracle", 500, 3),
        Cell("Hopper-v5", "bc_only", "few", "none", 0, 2),
        Cell("Hopper-v5", "bc_pref", "few", "oracle", 100, 0),
    ]
    assert _missing_lines(missing) == [
        "- bc_pref few oracle 500 labels: seeds 1, 3",
        "- pref_only oracle 500 labels: seed 1",
        "- bc_only few: seed 2",
        "- bc_pref few oracle 100 labels: seed 0",
    ]
    assert _missing_lines(missing, most=2)[-1] == "- … and 2 more"

