"""The targets table (``trainer.bench.targets``): a variant against its baselines, the
return's 95 % interval, and CPU time at the reference machine's speed."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.bench.aggregate import GridData
from trainer.bench.grid import GridSpec
from trainer.bench.stats import mean_interval
from trainer.bench.headline import label_waits
from trainer.bench.targets import loop_checks, target_checks


def test_a_variant_is_held_against_its_baselines_same_variant_and_the_plain_ones():
    """bc_pref+lowlr's targets compare it with pref_only+lowlr (the same PPO) where the grid
    has it, as well as with plain pref_only; labels-to-0.8 uses the same-PPO baseline."""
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


def test_the_cpu_time_target_is_held_at_the_reference_machines_speed():
    """The target "one run under 25 min of one core" is judged on the CPU time at the
    reference machine's speed, over the seeds whose machine's speed was recorded."""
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



def _headline_row(**kw):
    row = {"grid": "product", "env": "Hopper-v5", "path": "product", "demos": "bundled", "teacher": "oracle",
           "labels": 500, "steps": 1_000_000, "method": "default", "seeds": [0, 1, 2], "final": [1.2, 1.18, 1.16],
           "shipped": [1.2, 0.95, 1.16], "worst_over_bc": [0.9, 0.5, 0.6], "cpu_min": [30.0, 30.0, 30.0],
           "cpu_min_at_reference": [18.0, 19.0, 20.0]}  # fmt: skip
    row.update(kw)
    return row


def test_the_product_loops_targets_read_one_value_per_seed():
    """Each of the product loop's targets is judged on the default's per-seed values: a mean
    above the bar with one seed under 1.0 misses; 2 of 3 seeds under 0.8 × BC already miss
    "4 of 5"; a regime nobody ran is "not run yet"; a mistaken teacher's row on the
    in-process path counts and says its path."""
    checks = {target: (measured, verdict) for target, measured, verdict in loop_checks([
        _headline_row(),
        _headline_row(grid="default-in-process", path="in-process", teacher="mistake", final=[1.01, 1.0]),
        _headline_row(grid="paper", method="bc_pref", demos="few"),  # not the default: ignored
    ])}  # fmt: skip
    final = checks["final policy: mean ≥ 1.15, every seed ≥ 1.0 (product path, bundled demos)"]
    assert final == ("1.18 over 3 seeds (0: 1.20, 1: 1.18, 2: 1.16)", "**met**")
    assert checks["shipped policy: mean ≥ 1.15, every seed ≥ 1.0"][1] == "**missed**"  # 0.95 on seed 1
    assert checks["no collapse: worst round after PPO starts ≥ 0.8 × BC in 4 of 5 seeds"] == (
        "1 of 3 seeds (0.90, 0.50, 0.60)", "**missed**")
    assert checks["the paper's few-demo regime: mean ≥ 1.05, 95 % interval's low end ≥ 1.0"] == ("not run yet", "–")
    mistake = checks["a mistaken teacher (ε = 0.1): mean ≥ 1.0"]
    assert mistake[1] == "**met**" and "path in-process" in mistake[0]
    assert checks["≤ 20 CPU-min per 1M-step run"][1] == "**met**"  # 19.0 at the reference speed, 30 as measured


def test_no_collapse_stays_open_while_the_seeds_run_so_far_cannot_decide_it():
    [collapse] = [c for c in loop_checks([_headline_row(worst_over_bc=[0.9, 0.85, 0.6])]) if c[0].startswith("no ")]
    assert collapse[2] == "open (3 of 5 seeds run)"
    [done] = [c for c in loop_checks([_headline_row(seeds=[0, 1, 2, 3, 4], worst_over_bc=[0.9, 0.85, 0.6, 0.8, 0.95])])
              if c[0].startswith("no ")]  # fmt: skip
    assert done[1:] == ("4 of 5 seeds (0.90, 0.85, 0.60, 0.80, 0.95)", "**met**")


def test_the_few_demo_target_needs_an_interval_so_one_seed_leaves_it_open():
    few = "the paper's few-demo regime: mean ≥ 1.05, 95 % interval's low end ≥ 1.0"

    def verdict(finals):
        row = _headline_row(demos="few", seeds=list(range(len(finals))), final=finals)
        return {t: v for t, _, v in loop_checks([row])}[few]

    assert verdict([1.11]) == "open (one seed: no interval yet)"
    assert verdict([1.10, 1.12, 1.11]) == "**met**"
    assert verdict([1.30, 0.85, 1.05]) == "**missed**"  # mean 1.07, but the interval reaches below 1.0


def test_the_paced_target_reads_the_label_latency_of_a_run_at_a_persons_pace(tmp_path):
    """Latency counts only from a run whose teacher took ≥ 3 s an answer; the worst seed
    decides; the worker's per-label file gives the values (a resumed round's label: its
    last row)."""
    paced = "at a person's pace (3 s an answer): label → reward model mean < 15 s, p90 < 30 s"

    def check(*rows):
        return {t: (m, v) for t, m, v in loop_checks(list(rows))}[paced]

    instant = _headline_row(pace_s=0.0, label_to_model_mean_s=[1.0] * 3, label_to_model_p90_s=[2.0] * 3)
    assert check(instant) == ("not run yet", "–")
    slow = _headline_row(grid="product-paced", pace_s=3.0, seeds=[0], final=[1.1], wall_min=[80.0],
                         label_to_model_mean_s=[9.5], label_to_model_p90_s=[31.0])  # fmt: skip
    measured, verdict = check(instant, slow)
    assert verdict == "**missed**" and "p90 31.0 s" in measured and "80 min wall" in measured
    assert check(instant, dict(slow, label_to_model_p90_s=[24.0]))[1] == "**met**"

    (tmp_path / "label_latency.csv").write_text(
        "round,label_id,landed_at,used_at,wait_s\n1,7,a,b,40.0\n1,8,a,b,2.0\n1,7,a,b,4.0\n"
    )
    assert sorted(label_waits(tmp_path)) == [2.0, 4.0]
    assert label_waits(tmp_path / "missing") == []
