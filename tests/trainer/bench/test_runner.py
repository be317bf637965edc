"""Running the grid (``trainer.bench.runner``): a tiny grid end to end (real runs, real
MuJoCo), its resume, a cell another process holds, grids started together on one
directory, a stopped grid's cells, and the commands it records."""

from __future__ import annotations

import fcntl
import json
import re
import shutil

import pytest

from tests.trainer.bench.grid_support import TINY, cell_processes, csv_rows, first_cell, run_bench
from trainer.bench.cells import cell_dir
from trainer.bench.grid import GridSpec, load_spec


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    """A tiny grid (BC only, BC + preferences, preferences only; real runs, real MuJoCo),
    run once for the tests below that only read it."""
    out = tmp_path_factory.mktemp("tiny") / "grid"
    with pytest.MonkeyPatch.context() as mp:
        # The report lists the commands that made it, as typed (sys.argv).
        mp.setattr("sys.argv", ["/usr/bin/preflab", "bench", "paper", "--out", str(out)])
        result = run_bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert result.exit_code == 0, result.output
    assert "3 to run" in result.output
    return out


def _cell(out, method):
    return cell_dir(out, load_spec(out), first_cell(out, method))


@pytest.mark.slow
def test_a_grids_rounds_are_normalised_by_its_own_reference_returns(tiny_grid):
    out = tiny_grid
    ref = json.loads((out / "reference.json").read_text())
    assert ref["expert_return"] > 3000 and ref["random_return"] < 100
    rounds = csv_rows(out / "rounds.csv")
    by_method = {}
    for r in rounds:
        by_method.setdefault(r["method"], []).append(r)
    assert sorted(by_method) == ["bc_only", "bc_pref", "pref_only"]
    assert [r["round"] for r in by_method["bc_only"]] == ["0"]
    assert [r["round"] for r in by_method["bc_pref"]] == ["0", "1", "2"]
    assert [int(r["labels"]) for r in by_method["pref_only"]] == [0, 4, 8]
    for r in rounds:  # the report's normalisation, recomputed from the raw return
        want = (float(r["true_return_mean"]) - ref["random_return"]) / (ref["expert_return"] - ref["random_return"])
        assert float(r["normalized_return"]) == pytest.approx(want)
    # BC only and BC + preferences start from the same cloned policy (same seed, same demos).
    assert by_method["bc_only"][0]["true_return_mean"] == by_method["bc_pref"][0]["true_return_mean"]


@pytest.mark.slow
def test_the_summary_holds_each_runs_pick_and_its_cpu_time(tiny_grid):
    out = tiny_grid
    summary = csv_rows(out / "summary.csv")
    assert {(s["method"], s["seeds"]) for s in summary} == {("bc_only", "1"), ("bc_pref", "1"), ("pref_only", "1")}
    # The preference runs pick a policy with the learned reward; the pick is evaluated like a round.
    for method in ("bc_pref", "pref_only"):
        sel = json.loads((_cell(out, method) / "selection.json").read_text())
        assert 0 <= sel["round"] <= 2 and len(sel["scores"]) == 3
        assert sel["round"] == max(range(3), key=sel["scores"].__getitem__)
        assert [s for s in summary if s["method"] == method][0]["selected_rounds"] == str(sel["round"])
    timing = json.loads((_cell(out, "bc_pref") / "timing.json").read_text())
    assert 0 < timing["cpu_s"] and timing["starts"] == 1  # the run's own CPU time, for "25 min of one core"
    assert [start["probe_s"] > 0 for start in timing["per_start"]] == [True]  # ... and this machine's speed
    assert all(s["ref_cpu_seeds"] == "1" and float(s["ref_cpu_time_s_mean"]) > 0 for s in summary)
    assert all(float(s["cpu_time_s_mean"]) > 0 for s in summary)


@pytest.mark.slow
def test_the_report_lands_beside_the_grid_with_its_targets_figures_and_ppo_table(tiny_grid):
    out = tiny_grid
    doc = (out / "report.md").read_text()
    assert "| normalised return ≥ 0.9 (final round; the mean over seeds) | " in doc
    assert f"preflab bench paper --out {out}" in doc and "Cells finished: 3 of 3" in doc
    for link in re.findall(r"\]\(([^)]+\.svg)\)", doc):
        assert (out / link).read_text().startswith("<svg")
    # Every preference and PPO run records its update statistics, and the report tabulates them.
    ppo_section = doc.split("## How far PPO moves the policy per update")[1].split("## ")[0]
    assert [r["round"] for r in csv_rows(_cell(out, "bc_pref") / "ppo_stats.csv")] == ["1", "2"]
    assert "| BC + preferences (SB3's PPO lr 3e-4) | few | oracle | 8 | 1 |" in ppo_section
    assert "| preferences only | none | oracle | 8 | 1 |" in ppo_section
    fig4 = (out / "figures" / "fig4_few_oracle.svg").read_text()
    assert fig4.count('class="point"') == 6  # two methods with curves × three rounds; BC only is a line


@pytest.mark.slow
def test_a_rerun_skips_finished_cells_resumes_cut_off_ones_and_adds_new_methods(tiny_grid, tmp_path):
    """Stop anywhere and run again: finished cells are not rerun, a cell cut off after a
    round resumes from it, a cell whose binaries did not come back (from git) starts over,
    and a later call may add a method to the same directory (a copy of the tiny grid: a
    results directory may move)."""
    out = tmp_path / "grid"
    shutil.copytree(tiny_grid, out)
    metrics = _cell(out, "bc_pref") / "metrics.csv"
    before = metrics.read_text()
    again = run_bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert again.exit_code == 0, again.output
    assert "3 finished, 0 to run" in again.output
    assert metrics.read_text() == before

    # A cell cut off after round 1 (its state says so) is resumed, and only it runs.
    state_path = metrics.parent / "state.json"
    state = json.loads(state_path.read_text())
    state["completed_round"] = 1
    state_path.write_text(json.dumps(state))
    resumed = run_bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert resumed.exit_code == 0, resumed.output
    assert "2 finished, 1 to run" in resumed.output
    assert [r["round"] for r in csv_rows(metrics)] == ["0", "1", "2"]
    assert "resuming" in (metrics.parent / "run.log").read_text()

    # Results come back from git without their binaries: such a partial cell starts over.
    state["completed_round"] = 1
    state_path.write_text(json.dumps(state))
    (metrics.parent / "checkpoints" / "round_001" / "policy.zip").unlink()
    restarted = run_bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert restarted.exit_code == 0, restarted.output
    assert "restart bc_pref few oracle 8 labels seed 0" in restarted.output
    assert [r["round"] for r in csv_rows(metrics)] == ["0", "1", "2"]
    assert len(csv_rows(metrics.parent / "labels.csv")) == 8  # not the old labels plus new ones

    # A later call may add a method to the same directory; the report covers the union.
    added = run_bench(out, "--methods", "true_reward")
    assert added.exit_code == 0, added.output
    assert "1 cells, 0 finished, 1 to run" in added.output
    assert load_spec(out).methods == ("bc_only", "bc_pref", "pref_only", "true_reward")
    assert "Cells finished: 4 of 4" in (out / "report.md").read_text()


def test_a_cell_locked_by_another_process_is_left_alone(tmp_path):
    out = tmp_path / "grid"
    spec_args = ["--methods", "bc_only"]
    dry = run_bench(out, *spec_args, "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert "would run bc_only few seed 0" in dry.output
    # The dry run wrote nothing; lock the cell's directory as a running grid would.
    assert not (out / "grid.json").exists()
    spec = GridSpec(
        methods=("bc_only",), regimes=("few",), teachers=("oracle",), seeds=(0,), labels=8, sweep=(), steps=2048,
        rounds=2, eval_episodes=2,
        overrides={"n_envs": 2, "ppo_n_steps": 256, "value_warmup_timesteps": 512, "reward_epochs": 5,
                   "bc_updates": 50, "segments_per_round": 12},
    )  # fmt: skip
    directory = cell_dir(out, spec, spec.cells()[0])
    directory.mkdir(parents=True)
    with (directory / "cell.lock").open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = run_bench(out, *spec_args)
    assert "another `preflab bench` is running it" in result.output
    assert not (directory / "metrics.csv").exists()


@pytest.mark.slow
def test_bench_papers_started_together_on_one_directory_keep_every_grid(tmp_path):
    """Four `bench paper` processes, started at once on one results directory, each with
    its own seed: none fails on the shared grid.json, and the saved union has all four."""
    import subprocess
    import sys

    out = tmp_path / "grid"
    procs = [
        subprocess.Popen([sys.executable, "-m", "preflab", "bench", "paper", "--out", str(out),
                          "--doc", str(tmp_path / f"report{k}.md"), *TINY, "--methods", "bc_only", "--seeds", str(k)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for k in range(4)
    ]  # fmt: skip
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outputs
    saved = json.loads((out / "grid.json").read_text())
    assert sorted(saved["seeds"]) == [0, 1, 2, 3]
    assert len(json.loads((out / "commands.json").read_text())) == 4


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_a_stopped_bench_paper_leaves_no_cell_running(tmp_path, how):
    """Stopping `preflab bench paper` stops the cell it was running, even when it is killed
    outright: an orphaned cell would go on holding a core and writing its directory. The
    cell is then free for the same command to resume."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "grid"
    args = [a if a != "2048" else "400000" for a in TINY]  # a cell far longer than the test
    proc = subprocess.Popen([sys.executable, "-m", "preflab", "bench", "paper", "--out", str(out),
                             "--doc", str(tmp_path / "report.md"), *args, "--methods", "bc_pref"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    deadline = time.monotonic() + 180
    # Wait until the cell is running (it has logged), not merely started.
    while not ((cells := cell_processes(out)) and any(p.stat().st_size for p in out.glob("runs/**/run.log"))):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
        time.sleep(0.2)
    os.kill(proc.pid, getattr(signal, how))
    output = proc.communicate(timeout=60)[0]
    if how == "SIGTERM":
        assert proc.returncode == 130 and "interrupted: run the same command again to resume" in output, output
    deadline = time.monotonic() + 30
    while cell_processes(out) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert cell_processes(out) == [], f"cell process {cells} outlived `bench paper` ({how})"
    (lock,) = out.glob("runs/**/cell.lock")
    with lock.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if anything still holds it


def test_the_recorded_command_pastes_back_as_it_ran(tmp_path, monkeypatch):
    import shlex

    from trainer.bench.runner import _record_command

    argv = ["/venv/bin/preflab", "bench", "paper", "--sweep", "", "--methods", "bc_pref+lowlr", "--doc", "my doc.md"]
    monkeypatch.setattr("sys.argv", argv)
    _record_command(tmp_path)
    command = json.loads((tmp_path / "commands.json").read_text())[-1]["command"]
    assert command.startswith("preflab bench paper --sweep '' ")
    assert shlex.split(command) == ["preflab", *argv[1:]]

