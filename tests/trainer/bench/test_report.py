"""The report (``trainer.bench.report``, ``preflab bench report``): methods it does not
know, a grid's report beside its data (or where --doc says), the summary table and the
unfinished list. The env pages and the index: test_pages.py."""

from __future__ import annotations

import json
from dataclasses import asdict

from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.bench.grid_support import flat_text, write_grid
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
    doc = write_report(out, out / "report.md").read_text()
    assert "Cells finished: 0 of 1" in doc
    assert "from-a-newer-preflab" not in doc
    assert json.loads((out / "grid.json").read_text())["methods"] == ["bc_only", "bc_pref+from-a-newer-preflab"]


def test_bench_report_writes_a_grids_report_beside_its_data_or_where_doc_says(tmp_path, monkeypatch):
    """`preflab bench report --out GRID`: GRID/report.md with its figures in GRID/figures/;
    `--doc` chooses another file, its figures beside it under its own name."""
    monkeypatch.chdir(tmp_path)
    results = tmp_path / "benchmarks" / "results"
    spec = GridSpec(env_id="Humanoid-v5", methods=("bc_only",), regimes=("some",), teachers=("oracle",), seeds=(0,),
                    sweep=(), steps=4096, rounds=2, eval_episodes=1)  # fmt: skip
    root = write_grid(results, "paper-humanoid-v5", spec, {("bc_only", 0): [0.25]}, expert=5100.0)
    one = CliRunner().invoke(app, ["bench", "report", "--out", "benchmarks/results/paper-humanoid-v5"])
    assert one.exit_code == 0, one.output
    assert "report: benchmarks/results/paper-humanoid-v5/report.md" in one.output
    report = (root / "report.md").read_text()
    assert "Env Humanoid-v5" in report and "R_expert = 5100.0" in report and "4,096 PPO env steps" in report
    assert "](figures/fig4_some_oracle.svg)" in report and (root / "figures" / "fig4_some_oracle.svg").exists()
    assert not (tmp_path / "docs").exists()  # one grid's report touches no page
    chosen = CliRunner().invoke(app, ["bench", "report", "--out", str(root), "--doc", "elsewhere/humanoid.md"])
    assert chosen.exit_code == 0, chosen.output
    assert "](humanoid-figures/fig4_some_oracle.svg)" in (tmp_path / "elsewhere" / "humanoid.md").read_text()
    assert (tmp_path / "elsewhere" / "humanoid-figures" / "fig4_some_oracle.svg").exists()
    # Without a grid there is nothing to report.
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)
    none = CliRunner().invoke(app, ["bench", "report"])
    assert none.exit_code == 2 and "holds no grid" in flat_text(none)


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
