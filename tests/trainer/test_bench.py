"""``preflab bench paper``: a tiny grid end to end (real runs, real MuJoCo), its resume,
its report, and its refusals."""

from __future__ import annotations

import csv
import fcntl
import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from preflab.cli import app
from trainer.bench import Cell, GridSpec, _missing_lines, cell_dir, load_spec
from app.contract.budget import labels_schedule
from app.contract.settings import resolve
from trainer.run import normalized_return

TINY = [
    "--regimes", "few", "--teachers", "oracle", "--seeds", "0", "--labels", "8", "--sweep", "", "--steps", "2048",
    "--rounds", "2", "--eval-episodes", "2", "--set", "n_envs=2", "--set", "ppo_n_steps=256",
    "--set", "value_warmup_timesteps=512", "--set", "reward_epochs=5", "--set", "bc_updates=50",
    "--set", "segments_per_round=12",
]  # fmt: skip


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def _bench(out, *args):
    return CliRunner().invoke(app, ["bench", "paper", "--out", str(out), "--doc", str(out / "results.md"), *TINY, *args])


def test_normalised_return_is_zero_for_random_and_one_for_the_expert():
    assert normalized_return(10.0, 110.0, 10.0) == 0.0
    assert normalized_return(110.0, 110.0, 10.0) == 1.0
    assert normalized_return(60.0, 110.0, 10.0) == pytest.approx(0.5)
    assert normalized_return(60.0, None, 10.0) == ""


@pytest.mark.slow
def test_tiny_grid_runs_resumes_and_reports(tmp_path, monkeypatch):
    out = tmp_path / "grid"
    # The report lists the commands that made it, as typed (sys.argv).
    monkeypatch.setattr("sys.argv", ["/usr/bin/preflab", "bench", "paper", "--out", str(out)])
    result = _bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert result.exit_code == 0, result.output
    assert "3 to run" in result.output

    ref = json.loads((out / "reference.json").read_text())
    assert ref["expert_return"] > 3000 and ref["random_return"] < 100
    rounds = _rows(out / "rounds.csv")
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

    summary = _rows(out / "summary.csv")
    assert {(s["method"], s["seeds"]) for s in summary} == {("bc_only", "1"), ("bc_pref", "1"), ("pref_only", "1")}
    # The preference runs pick a policy with the learned reward; the pick is evaluated like a round.
    for method in ("bc_pref", "pref_only"):
        sel = json.loads((cell_dir(out, load_spec(out), _cell(out, method)) / "selection.json").read_text())
        assert 0 <= sel["round"] <= 2 and len(sel["scores"]) == 3 and sel["round"] == max(range(3), key=sel["scores"].__getitem__)
        assert [s for s in summary if s["method"] == method][0]["selected_rounds"] == str(sel["round"])
    timing = json.loads((cell_dir(out, load_spec(out), _cell(out, "bc_pref")) / "timing.json").read_text())
    assert 0 < timing["cpu_s"] and timing["starts"] == 1  # the run's own CPU time, for "25 min of one core"
    assert [start["probe_s"] > 0 for start in timing["per_start"]] == [True]  # ... and this machine's speed
    assert all(s["ref_cpu_seeds"] == "1" and float(s["ref_cpu_time_s_mean"]) > 0 for s in summary)
    assert all(float(s["cpu_time_s_mean"]) > 0 for s in summary)

    doc = (out / "results.md").read_text()
    assert "| normalised return ≥ 0.9 (final round; the mean over seeds) | " in doc
    assert f"preflab bench paper --out {out}" in doc and "Cells finished: 3 of 3" in doc
    for link in re.findall(r"\]\(([^)]+\.svg)\)", doc):
        svg = (out / link).read_text()
        assert svg.startswith("<svg")
    # Every preference and PPO run records its update statistics, and the report tabulates them.
    ppo_section = doc.split("## How far PPO moves the policy per update")[1].split("## ")[0]
    stats = _rows(cell_dir(out, load_spec(out), _cell(out, "bc_pref")) / "ppo_stats.csv")
    assert [r["round"] for r in stats] == ["1", "2"]
    assert "| BC + preferences (SB3's PPO lr 3e-4) | few | oracle | 8 | 1 |" in ppo_section
    assert "| preferences only | none | oracle | 8 | 1 |" in ppo_section
    fig4 = (out / "results-figures" / "fig4_few_oracle.svg").read_text()
    assert fig4.count('class="point"') == 6  # two methods with curves × three rounds; BC only is a line

    # Starting again finds everything finished and runs nothing.
    metrics = cell_dir(out, load_spec(out), _cell(out, "bc_pref")) / "metrics.csv"
    before = metrics.read_text()
    again = _bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert again.exit_code == 0, again.output
    assert "3 finished, 0 to run" in again.output
    assert metrics.read_text() == before

    # A cell cut off after round 1 (its state says so) is resumed, and only it runs.
    state_path = metrics.parent / "state.json"
    state = json.loads(state_path.read_text())
    state["completed_round"] = 1
    state_path.write_text(json.dumps(state))
    resumed = _bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert resumed.exit_code == 0, resumed.output
    assert "2 finished, 1 to run" in resumed.output
    assert [r["round"] for r in _rows(metrics)] == ["0", "1", "2"]
    assert "resuming" in (metrics.parent / "run.log").read_text()

    # Results come back from git without their binaries: such a partial cell starts over.
    state["completed_round"] = 1
    state_path.write_text(json.dumps(state))
    (metrics.parent / "checkpoints" / "round_001" / "policy.zip").unlink()
    restarted = _bench(out, "--methods", "bc_only,bc_pref,pref_only")
    assert restarted.exit_code == 0, restarted.output
    assert "restart bc_pref few oracle 8 labels seed 0" in restarted.output
    assert [r["round"] for r in _rows(metrics)] == ["0", "1", "2"]
    assert len(_rows(metrics.parent / "labels.csv")) == 8  # not the old labels plus new ones

    # A later call may add a method to the same directory; the report covers the union.
    added = _bench(out, "--methods", "true_reward")
    assert added.exit_code == 0, added.output
    assert "1 cells, 0 finished, 1 to run" in added.output
    assert load_spec(out).methods == ("bc_only", "bc_pref", "pref_only", "true_reward")
    assert "Cells finished: 4 of 4" in (out / "results.md").read_text()


def _text(result) -> str:
    """CLI output with typer's error box (borders, wrapping) flattened."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())


def _cell(out, method):
    spec = load_spec(out)
    return next(c for c in spec.cells() if c.method == method)


def test_a_cell_locked_by_another_process_is_left_alone(tmp_path):
    out = tmp_path / "grid"
    spec_args = ["--methods", "bc_only"]
    dry = _bench(out, *spec_args, "--dry-run")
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
        result = _bench(out, *spec_args)
    assert "another `preflab bench` is running it" in result.output
    assert not (directory / "metrics.csv").exists()


def test_bad_grid_settings_are_refused_with_a_message(tmp_path):
    out = tmp_path / "grid"
    bad = _bench(out, "--methods", "bc_pref,dagger")
    assert bad.exit_code == 2 and "unknown method(s) dagger" in _text(bad)
    bad = _bench(out, "--sweep-methods", "pref_only,dagger")
    assert bad.exit_code == 2 and "unknown method(s) dagger" in _text(bad)
    bad = _bench(out, "--methods", "bc_pref+rollback")  # lost its comparison: its cells stay, no new ones
    assert bad.exit_code == 2 and "archived method(s) bc_pref+rollback" in _text(bad)
    bad = _bench(out, "--set", "seed=3")
    assert bad.exit_code == 2 and "cannot set seed" in _text(bad)
    bad = _bench(out, "--set", "n_envs=many")
    assert bad.exit_code == 2 and "n_envs: Input should be a valid integer" in _text(bad)
    bad = _bench(out, "--set", "skip_fallen_windows=maybe")
    assert bad.exit_code == 2 and "'maybe' is not true or false" in _text(bad)
    bad = _bench(out, "--env", "Walker2d-v5")  # no bundled demos: said so, with how to get some
    assert bad.exit_code == 2 and "bundles no demos for 'Walker2d-v5'" in _text(bad) and "demos collect" in _text(bad)
    assert not out.exists()
    # A directory keeps one budget: another --steps is refused, nothing there changes.
    (out).mkdir()
    first = _bench(out, "--methods", "bc_only")
    assert first.exit_code == 0, first.output
    grid = (out / "grid.json").read_text()
    other = CliRunner().invoke(app, ["bench", "paper", "--out", str(out), *TINY, "--methods", "bc_only", "--steps", "4096"])
    assert other.exit_code == 2 and "other settings" in _text(other) and "steps 2048 there" in _text(other)
    assert (out / "grid.json").read_text() == grid
    missing = CliRunner().invoke(app, ["bench", "report", "--out", str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "no grid.json" in _text(missing)


def test_the_report_leaves_out_methods_this_version_does_not_know(tmp_path):
    """A `bench paper` started before another one added a method to the same directory
    writes its report at the end: the method it does not know is left out, not a crash."""
    from dataclasses import asdict

    from trainer.bench import GridSpec, write_report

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
    from dataclasses import asdict

    from trainer.bench import GridSpec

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


def test_a_variant_is_held_against_its_baselines_same_variant_and_the_plain_ones():
    """bc_pref+lowlr's targets compare it with pref_only+lowlr (the same PPO) where the grid
    has it, as well as with plain pref_only; labels-to-0.8 uses the same-PPO baseline."""
    from trainer.bench import GridData, GridSpec, target_checks

    def row(method, final, labels_to=None, reached="0/3"):
        uses = method.startswith(("bc_pref", "pref_only"))
        return {"method": method, "regime": "none" if method.startswith("pref_only") else "few",
                "teacher": "oracle" if uses else "none", "label_budget": 500 if uses else 0,
                "final_norm_mean": final, "selected_norm_mean": None, "labels_to_0.8": labels_to,
                "reached_0.8": reached, "worst_vs_start_mean": 1.5, "rounds_below_start_mean": 0.0,
                "rounds_done": 10, "cpu_time_s_mean": 600.0, "wall_time_s_mean": 900.0}  # fmt: skip

    spec = GridSpec(methods=("bc_pref+lowlr", "pref_only", "pref_only+lowlr"), regimes=("few",), teachers=("oracle",))
    summary = [row("bc_pref+lowlr", 0.9, 150, "3/3"), row("pref_only", 0.05, None), row("pref_only+lowlr", 0.6, 400, "1/3")]
    checks = {t: (m, v) for t, m, v in target_checks(GridData(spec, {}, [], summary, {}, {}), "bc_pref+lowlr")}
    assert checks["≥ 1.3× preferences only, lr 1e-4"] == ("0.90 vs 0.60 (1.50×)", "**met**")
    assert checks["≥ 1.3× preferences only (SB3's PPO lr 3e-4)"][1] == "**met**"
    assert checks["labels to reach 0.8: ≥ 2× fewer than preferences only, lr 1e-4"][1] == "**met**"  # 400 vs 150
    # Without the variant in the grid, the plain baseline is the one.
    plain = {t for t, _, _ in target_checks(GridData(spec, {}, [], summary[:2], {}, {}), "bc_pref+lowlr")}
    assert "≥ 1.3× preferences only" in plain and "≥ 1.3× preferences only, lr 1e-4" not in plain
    # A variant of the variant (bc_pref+lowlr+alive) meets the longest shared one (pref_only+lowlr).
    alive = [dict(summary[0], method="bc_pref+lowlr+alive"), *summary[1:]]
    deeper = {t for t, _, _ in target_checks(GridData(spec, {}, [], alive, {}, {}), "bc_pref+lowlr+alive")}
    assert "≥ 1.3× preferences only, lr 1e-4" in deeper and "≥ 1.3× preferences only (SB3's PPO lr 3e-4)" in deeper


def test_the_return_target_shows_the_means_95_percent_interval_over_seeds():
    """Five seeds whose mean meets 0.9 by a little: the targets table says how uncertain
    that mean is (t with 4 degrees of freedom), so a reader sees it is not settled."""
    from trainer.bench import GridData, GridSpec, mean_interval, target_checks

    finals = np.array([0.90, 0.81, 1.09, 0.87, 0.93])
    lo, hi = mean_interval(float(finals.mean()), float(finals.std()), 5)
    half = 2.776 * finals.std(ddof=1) / np.sqrt(5)
    assert (lo, hi) == (pytest.approx(finals.mean() - half), pytest.approx(finals.mean() + half))
    assert mean_interval(0.9, 0.0, 1) is None  # one seed has no interval

    spec = GridSpec(methods=("bc_pref",), regimes=("few",), teachers=("oracle",))
    ours = {"method": "bc_pref", "regime": "few", "teacher": "oracle", "label_budget": 500, "seeds": 5,
            "final_norm_mean": float(finals.mean()), "final_norm_std": float(finals.std()), "selected_norm_mean": None,
            "labels_to_0.8": 100, "reached_0.8": "5/5", "worst_vs_start_mean": 1.5, "rounds_below_start_mean": 0.0,
            "rounds_done": 10, "cpu_time_s_mean": 600.0, "wall_time_s_mean": 900.0}  # fmt: skip
    checks = {t: (m, v) for t, m, v in target_checks(GridData(spec, {}, [], [ours], {}, {}))}
    measured, verdict = checks["normalised return ≥ 0.9 (final round; the mean over seeds)"]
    assert measured == f"0.92 (95 % interval {lo:.2f} to {hi:.2f} over 5 seeds)" and verdict == "**met**"
    assert lo < 0.9  # the interval reaches below the target the mean meets


def test_the_late_rounds_mean_shows_a_seed_that_collapsed_only_in_its_last_round():
    """The summary's "late" figure is each seed's mean over the last half of its rounds:
    a run at the expert's level for rounds 3-9 that fell in round 10 reads 0.84 there
    (and 0.2 as its final), one that never got there reads low on both."""
    from trainer.bench import GridData, GridSpec, _seed_stats, _summary_table

    def rows(norms):
        return [{"round": r, "normalized_return": n, "true_return_mean": 100 + 1000 * n, "labels": 50 * r,
                 "return_corr": "", "wall_time_s": 1.0} for r, n in enumerate(norms)]  # fmt: skip

    collapsed = _seed_stats(rows([0.1, 0.5, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2]))
    assert collapsed["final"] == 0.2 and collapsed["late"] == pytest.approx(0.84)
    slow = _seed_stats(rows([0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]))
    assert slow["late"] == pytest.approx(0.4)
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
    from trainer.bench import target_checks

    checks = {t: (m, v) for t, m, v in target_checks(data)}
    assert checks["… the pick scored by the reward PPO trained on (the low fallen reward after a fall)"] == (
        "0.95 (rounds 8, over 1 of 2 seeds)", "**met**")  # fmt: skip


def test_cpu_time_is_held_against_the_reference_machines_speed(tmp_path):
    """A cell's CPU time is scaled by its machine's speed (a probe run before each start)
    to the reference machine's: "25 min of one core here" means one machine kind, whose
    machines were 3.9× apart per core from one session to the next."""
    from trainer.bench import REFERENCE_PROBE_S, GridData, GridSpec, _add_timing, _cpu_seconds, target_checks

    slow_then_fast = tmp_path / "a"
    slow_then_fast.mkdir()
    _add_timing(slow_then_fast, wall=700, cpu=600, probe=REFERENCE_PROBE_S * 3)  # a machine 3× slower
    _add_timing(slow_then_fast, wall=400, cpu=300, probe=REFERENCE_PROBE_S)
    assert _cpu_seconds(slow_then_fast) == 900
    assert _cpu_seconds(slow_then_fast, at_reference_speed=True) == pytest.approx(200 + 300)
    # One start on a machine whose speed was not measured: the scaled total is unknown.
    unmeasured = tmp_path / "b"
    unmeasured.mkdir()
    _add_timing(unmeasured, wall=70, cpu=60, probe=None)
    _add_timing(unmeasured, wall=70, cpu=60, probe=REFERENCE_PROBE_S)
    assert _cpu_seconds(unmeasured) == 120 and _cpu_seconds(unmeasured, at_reference_speed=True) is None
    # A cell's process samples its machine's speed as it runs; the grid keeps the median.
    import time

    from trainer.bench import SPEED_FILE, _cell_speed, _sample_speed

    stop = _sample_speed(tmp_path / SPEED_FILE, every=0.01)
    deadline = time.monotonic() + 30
    try:
        while time.monotonic() < deadline:
            try:
                if len(json.loads((tmp_path / SPEED_FILE).read_text())) >= 3:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
    finally:
        stop()
    speed = _cell_speed(tmp_path, fallback=None)
    assert speed is not None and 0 < speed < 10 and not (tmp_path / SPEED_FILE).exists()
    assert _cell_speed(tmp_path, fallback=0.3) == 0.3  # no samples (the peer's cells): the grid's own probe
    # The scaling uses the reference value of the report's code, not the one of the run's.
    older = tmp_path / "c"
    older.mkdir()
    (older / "timing.json").write_text(json.dumps({"wall_s": 70, "cpu_s": 60, "starts": 1, "probe_s": [REFERENCE_PROBE_S / 2]}))
    assert _cpu_seconds(older, at_reference_speed=True) == pytest.approx(120)

    row = {"method": "bc_pref", "regime": "few", "teacher": "oracle", "label_budget": 500, "seeds": 3,
           "final_norm_mean": 0.9, "selected_norm_mean": None, "labels_to_0.8": None, "reached_0.8": "0/3",
           "worst_vs_start_mean": 1.5, "rounds_below_start_mean": 0.0, "rounds_done": 10,
           "cpu_time_s_mean": 3000.0, "wall_time_s_mean": 3100.0, "ref_cpu_time_s_mean": 1200.0, "ref_cpu_seeds": 3}  # fmt: skip
    spec = GridSpec(methods=("bc_pref",), regimes=("few",), teachers=("oracle",))
    checks = {t: (m, v) for t, m, v in target_checks(GridData(spec, {}, [], [row], {}, {}), "bc_pref")}
    assert checks["one run under 25 min of one core"] == (
        "20.0 CPU-min at the reference speed (50.0 CPU-min as measured)", "**met**")  # fmt: skip
    partly = dict(row, ref_cpu_time_s_mean=1800.0, ref_cpu_seeds=2)
    checks = {t: (m, v) for t, m, v in target_checks(GridData(spec, {}, [], [partly], {}, {}), "bc_pref")}
    assert checks["one run under 25 min of one core"] == (
        "30.0 CPU-min at the reference speed, over the 2 of 3 seeds whose machine's speed was recorded"
        " (50.0 CPU-min as measured, all seeds)", "**missed**")  # fmt: skip
    unscaled = dict(row, ref_cpu_time_s_mean=None, ref_cpu_seeds=0)
    checks = {t: (m, v) for t, m, v in target_checks(GridData(spec, {}, [], [unscaled], {}, {}), "bc_pref")}
    assert checks["one run under 25 min of one core"][1] == "**missed**"  # 50 CPU-min, speed unknown


def test_set_casts_true_and_false_for_switches():
    from preflab.commands.bench import _parse_set

    got = _parse_set(["skip_fallen_windows=true", "ppo_lr_anneal=False", "rollback=0", "n_envs=4"])
    assert got == {"skip_fallen_windows": True, "ppo_lr_anneal": False, "rollback": False, "n_envs": 4}


def test_the_recorded_command_pastes_back_as_it_ran(tmp_path, monkeypatch):
    import shlex

    from trainer.bench import _record_command

    argv = ["/venv/bin/preflab", "bench", "paper", "--sweep", "", "--methods", "bc_pref+lowlr", "--doc", "my doc.md"]
    monkeypatch.setattr("sys.argv", argv)
    _record_command(tmp_path)
    command = json.loads((tmp_path / "commands.json").read_text())[-1]["command"]
    assert command.startswith("preflab bench paper --sweep '' ")
    assert shlex.split(command) == ["preflab", *argv[1:]]


def test_the_label_sweep_runs_the_methods_asked_for(tmp_path):
    out = tmp_path / "grid"
    listed = _bench(out, "--methods", "bc_only,default,pref_only", "--sweep", "40,80",
                    "--sweep-methods", "default", "--dry-run")  # fmt: skip
    assert listed.exit_code == 0, listed.output
    would = [line for line in listed.output.splitlines() if "would run" in line]
    swept = [line for line in would if " 40 labels" in line or " 80 labels" in line]
    assert len(swept) == 2 and all("default few oracle" in line for line in swept)
    assert not out.exists() or not (out / "grid.json").exists()  # a dry run writes nothing


@pytest.mark.parametrize(
    ("labels", "first", "later"), [(100, 25, [9, 9, 9, 8, 8, 8, 8, 8, 8]), (200, 25, [20] * 4 + [19] * 5), (500, 50, [50] * 9)]
)
def test_the_min25_method_asks_round_1_for_what_preflab_run_does(labels, first, later):
    """`…+anneal+min25` works its first-round share out per label budget, as the Hopper
    preset does: 25 labels in round 1 where an even split gives fewer."""
    spec = GridSpec()
    cell = Cell("Hopper-v5", "bc_pref+lowlr+alive+fall+anneal+min25", "few", "oracle", labels, 0)
    config = spec.run_config(cell)
    assert labels_schedule(labels, config.rounds, config.first_round_labels) == [first, *later]
    product = resolve("Hopper-v5", {"labels": labels})
    assert config.round_labels() == product.round_labels()
    assert config.ppo_lr_anneal and config.skip_fallen_windows and config.fallen_learned_reward == -3.0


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


def _cell_processes(out):
    """Pids of the `python -m trainer.bench run-cell` processes running a cell under ``out``."""
    import os

    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"run-cell" in argv and any(str(out).encode() in a for a in argv) and state != "Z":
            pids.append(int(entry))
    return pids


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
    while not ((cells := _cell_processes(out)) and any(p.stat().st_size for p in out.glob("runs/**/run.log"))):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
        time.sleep(0.2)
    os.kill(proc.pid, getattr(signal, how))
    output = proc.communicate(timeout=60)[0]
    if how == "SIGTERM":
        assert proc.returncode == 130 and "interrupted: run the same command again to resume" in output, output
    deadline = time.monotonic() + 30
    while _cell_processes(out) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _cell_processes(out) == [], f"cell process {cells} outlived `bench paper` ({how})"
    (lock,) = out.glob("runs/**/cell.lock")
    with lock.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if anything still holds it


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


@pytest.mark.slow
def test_a_product_path_cell_runs_the_server_worker_and_teacher_and_reads_like_a_run(tmp_path):
    """`--path product`: the cell is a real server, the worker and the oracle labelling
    over REST; its directory is an ordinary run directory (the report reads it) holding
    exactly the label budget, and it runs the env's product preset."""
    out = tmp_path / "product"
    result = _bench(out, "--methods", "default", "--regimes", "bundled", "--path", "product")
    assert result.exit_code == 0, result.output
    spec = load_spec(out)
    cell = Cell("Hopper-v5", "default", "bundled", "oracle", 8, 0)
    directory = cell_dir(out, spec, cell)
    assert [r["round"] for r in _rows(directory / "metrics.csv")] == ["0", "1", "2"]
    labels = _rows(directory / "labels.csv")
    assert len(labels) == 8 and {r["round"] for r in labels} == {"1", "2"}  # 4 a round, none beyond the budget
    assert (directory / "preflab.db").exists() and list((directory / "clips").rglob("*.mp4"))
    saved = json.loads((directory / "config.json").read_text())
    assert saved["fallen_learned_reward"] == -3.0 and saved["ppo_lr"] == 1e-4 and saved["n_demo_segments"] == 0
    shipped = json.loads((directory / "best_policy.json").read_text())["round"]
    assert shipped == json.loads((directory / "selection.json").read_text())["ppo_reward_pick"]["round"]
    assert any(r["method"] == "default" for r in _rows(out / "rounds.csv"))
    # The machine-readable summary: one value per seed, on the path it ran.
    from trainer.headline import write_headline

    rows = json.loads(write_headline([out], tmp_path / "headline.json").read_text())["rows"]
    assert [(r["env"], r["path"], r["demos"], r["labels"], r["seeds"]) for r in rows] == [
        ("Hopper-v5", "product", "bundled", 8, [0])
    ]
    assert len(rows[0]["final"]) == len(rows[0]["shipped"]) == len(rows[0]["cpu_min"]) == 1
    # The same grid started again finds the cell done; an in-process grid may not share the directory.
    again = _bench(out, "--methods", "default", "--regimes", "bundled", "--path", "product")
    assert again.exit_code == 0 and "0 to run" in again.output
    other = _bench(out, "--methods", "default", "--regimes", "bundled")
    assert other.exit_code == 2 and "path" in _text(other)


def test_the_fair_ceiling_is_plain_sb3_ppo_from_scratch_and_from_a_clone(tmp_path):
    """`sb3_ppo` and `sb3_ppo_bc`: SB3's PPO with common MuJoCo settings on the true
    reward, evaluated like every run, read by the report like any cell."""
    out = tmp_path / "ceiling"
    result = _bench(out, "--methods", "sb3_ppo,sb3_ppo_bc", "--regimes", "some", "--steps", "4096")
    assert result.exit_code == 0, result.output
    rounds = _rows(out / "rounds.csv")
    by_method = {m: [r for r in rounds if r["method"] == m] for m in ("sb3_ppo", "sb3_ppo_bc")}
    assert {m: [r["round"] for r in rs] for m, rs in by_method.items()} == {"sb3_ppo": ["0", "1", "2"], "sb3_ppo_bc": ["0", "1", "2"]}
    assert [int(r["env_steps"]) for r in by_method["sb3_ppo"]] == [0, 2048, 4096]
    assert {r["regime"] for r in by_method["sb3_ppo"]} == {"none"} and {r["regime"] for r in by_method["sb3_ppo_bc"]} == {"some"}
    # The clone starts far above a random network on the same env.
    assert float(by_method["sb3_ppo_bc"][0]["normalized_return"]) > float(by_method["sb3_ppo"][0]["normalized_return"]) + 0.2
    saved = json.loads((cell_dir(out, load_spec(out), Cell("Hopper-v5", "sb3_ppo", "none", "none", 0, 0)) / "config.json").read_text())
    assert saved["settings"]["n_envs"] == 4 and saved["settings"]["net_arch"] == [256, 256]
    assert {s["method"] for s in _rows(out / "summary.csv")} == {"sb3_ppo", "sb3_ppo_bc"}
    again = _bench(out, "--methods", "sb3_ppo,sb3_ppo_bc", "--regimes", "some", "--steps", "4096")
    assert again.exit_code == 0 and "0 to run" in again.output
