"""Targets, each measured and met or missed.

- ``target_checks``: the paper comparison's targets for a BC + preferences method at the
  headline budget (return, the learned reward's pick, the ratio to its baselines, labels
  to 0.8, the dip after PPO starts, CPU time), from a grid's summary;
- ``loop_checks``: the product loop's targets on Hopper-v5 (what `preflab up` runs, its
  few-demo regime, a mistaken teacher, a small label budget, CPU time), from the rows of
  ``benchmarks/headline.json`` (one value per seed)."""

from __future__ import annotations

from typing import Any

from trainer.bench.aggregate import GridData
from trainer.bench.markdown import fmt
from trainer.bench.methods import METHOD_LABELS, METHODS
from trainer.bench.stats import mean_interval

Check = tuple[str, str, str]


def target_checks(data: GridData, method: str = "bc_pref") -> list[Check]:
    """(target, measured, verdict) for issue 5's targets on ``method``'s headline cell."""
    spec = data.spec
    teacher = "oracle" if "oracle" in spec.teachers else spec.teachers[0]
    regime = "few" if "few" in spec.regimes else spec.regimes[0]
    ours = _find(data.summary, method, regime, teacher, spec.labels)
    if ours is None:
        return [("BC + preferences at the headline budget", "not run yet", "–")]
    final = ours["final_norm_mean"]
    peers = _baselines(data, method, regime, teacher)
    checks = _return_checks(ours)
    checks += _ratio_checks(data, final, peers, regime, teacher)
    checks.append(_labels_check(data, ours, peers[0], regime, teacher))
    dip = ours["worst_vs_start_mean"]
    checks.append(
        ("dip after PPO starts (worst round ÷ BC's return; rounds below BC)",
         f"{fmt(dip)}; {fmt(ours['rounds_below_start_mean'], 1)} of {ours['rounds_done']} rounds", "reported"),
    )  # fmt: skip
    checks.append(_cpu_check(ours))
    return checks


def _find(summary: list[dict[str, Any]], method: str, regime: str, teacher: str, labels: int) -> dict[str, Any] | None:
    for s in summary:
        if (
            (s["method"], s["label_budget"]) == (method, labels)
            and s["regime"] in (regime, "none")
            and s["teacher"] in (teacher, "none")
        ):
            return s
    return None


def _with_interval(s: dict[str, Any]) -> str:
    """The final mean with its 95 % interval over seeds, as the targets table shows it."""
    n = int(s.get("seeds") or 0)
    ci = mean_interval(s["final_norm_mean"], s.get("final_norm_std"), n)
    if ci is None:
        return f"{fmt(s['final_norm_mean'])} (1 seed)" if n == 1 else fmt(s["final_norm_mean"])
    return f"{fmt(s['final_norm_mean'])} (95 % interval {ci[0]:.2f} to {ci[1]:.2f} over {n} seeds)"


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


def _return_checks(ours: dict[str, Any]) -> list[Check]:
    """The final return's targets, and those of the policies the learned reward picks."""
    final = ours["final_norm_mean"]
    checks: list[Check] = []
    checks.append(("normalised return ≥ 0.9 (final round; the mean over seeds)", _with_interval(ours),
                   _verdict(final is not None and final >= 0.9)))  # fmt: skip
    checks.append(("… and > 1.0 (outdo the demonstrator)", fmt(final), _verdict(final is not None and final > 1.0)))
    chosen = ours["selected_norm_mean"]
    if chosen is not None:
        checks.append(
            ("normalised return ≥ 0.9, the round's policy the learned reward picks (no true reward used)",
             f"{fmt(chosen)} (rounds {ours['selected_rounds']})", _verdict(chosen >= 0.9)),
        )  # fmt: skip
    by_ppo = ours.get("ppo_picked_norm_mean")
    if by_ppo is not None:
        n, seeds = int(ours.get("ppo_picked_seeds") or 0), int(ours["seeds"])
        over = "" if n == seeds else f", over {n} of {seeds} seeds"
        checks.append(
            ("… the pick scored by the reward PPO trained on (the low fallen reward after a fall)",
             f"{fmt(by_ppo)} (rounds {ours.get('ppo_picked_rounds', '')}{over})", _verdict(by_ppo >= 0.9)),
        )  # fmt: skip
    return checks


def _baselines(data: GridData, method: str, regime: str, teacher: str) -> list[tuple[str, str]]:
    """(method, label) of the baselines ``method`` is held against: preferences only first.

    A variant (bc_pref+lowlr) is held against its baselines' same variant (pref_only+lowlr:
    the same PPO) where the grid has it, and against the plain baselines. For a variant of
    a variant (bc_pref+lowlr+alive) the longest shared part counts (pref_only+lowlr)."""
    parts = method.split("+")[1:]
    peers: list[tuple[str, str]] = []
    for other, label in (("pref_only", "preferences only"), ("imitation", "the imitation peer")):
        for k in range(len(parts), 0, -1):
            variant = "+".join([other, *parts[:k]])
            if variant in METHODS and _find(data.summary, variant, regime, teacher, data.spec.labels) is not None:
                peers.append((variant, METHOD_LABELS.get(variant, variant)))
                label += " (its own PPO settings)" if other == "imitation" else " (SB3's PPO lr 3e-4)"
                break
        peers.append((other, label))
    return peers


def _ratio_checks(data: GridData, final: Any, peers: list[tuple[str, str]], regime: str, teacher: str) -> list[Check]:
    """≥ 1.3× each baseline's final return, and above BC only's."""
    checks: list[Check] = []
    for other, label in peers:
        peer = _find(data.summary, other, regime, teacher, data.spec.labels)
        if peer is None or peer["final_norm_mean"] is None:
            checks.append((f"≥ 1.3× {label}", "not run", "–"))
            continue
        base = peer["final_norm_mean"]
        if base > 0:
            ratio = final / base
            checks.append((f"≥ 1.3× {label}", f"{fmt(final)} vs {fmt(base)} ({fmt(ratio)}×)", _verdict(ratio >= 1.3)))
        else:  # a ratio to a return at or below a random policy's means nothing
            checks.append(
                (f"≥ 1.3× {label}", f"{fmt(final)} vs {fmt(base)} (at or below random)", _verdict(final > 0.1))
            )
    bc = _find(data.summary, "bc_only", regime, "none", 0)
    if bc is not None:
        checks.append(
            (
                "above BC only",
                f"{fmt(final)} vs {fmt(bc['final_norm_mean'])}",
                _verdict(final > bc["final_norm_mean"]),
            )
        )
    return checks


def _labels_check(data: GridData, ours: dict[str, Any], pref_peer: tuple[str, str], regime: str, teacher: str) -> Check:
    """Labels to reach 0.8: at least 2× fewer than preferences only (the same variant
    where the grid has it)."""
    pref = _find(data.summary, pref_peer[0], regime, teacher, data.spec.labels)
    ours_l, pref_l = ours["labels_to_0.8"], (pref or {}).get("labels_to_0.8")
    measured = (
        f"{fmt(ours_l, 0)} ({ours['reached_0.8']} seeds) vs {fmt(pref_l, 0)} ({(pref or {}).get('reached_0.8', '–')})"
    )
    if ours_l is None:
        verdict = "missed (0.8 never reached)"
    elif pref_l is None:
        verdict = "met (preferences only never reached 0.8)" if pref else "–"
    else:
        verdict = _verdict(pref_l >= 2 * ours_l)
    return (f"labels to reach 0.8: ≥ 2× fewer than {pref_peer[1]}", measured, verdict)


def _cpu_check(ours: dict[str, Any]) -> Check:
    """One run under 25 min of one core, at the reference machine's speed where known."""
    cpu, wall, ref = ours["cpu_time_s_mean"], ours["wall_time_s_mean"], ours.get("ref_cpu_time_s_mean")
    if ref is not None:
        # Held against the reference machine's speed (REFERENCE_PROBE_S): the target's
        # "here" is one machine kind, whose machines differed 3.9× per core by session.
        seeds = ours.get("ref_cpu_seeds") or 0
        if seeds == ours["seeds"]:
            measured = f"{ref / 60:.1f} CPU-min at the reference speed ({cpu / 60:.1f} CPU-min as measured)"
        else:
            measured = (f"{ref / 60:.1f} CPU-min at the reference speed, over the {seeds} of {ours['seeds']} seeds "
                        f"whose machine's speed was recorded ({cpu / 60:.1f} CPU-min as measured, all seeds)")  # fmt: skip
        return ("one run under 25 min of one core", measured, _verdict(ref < 25 * 60))
    if cpu is not None:
        wall_text = f"{wall / 60:.1f} min wall on a shared machine; " if wall else ""
        measured = f"{cpu / 60:.1f} CPU-min ({wall_text}the machine's speed was not recorded)"
        return ("one run under 25 min of one core", measured, _verdict(cpu < 25 * 60))
    measured = f"{fmt(wall / 60 if wall else None, 1)} min wall (CPU time not recorded; the machine was shared)"
    return ("one run under 25 min of one core", measured, "not measured")


# ----------------------------------------------------------------- the product loop's


def _default_rows(rows: list[dict[str, Any]], **want: Any) -> list[dict[str, Any]]:
    """The default method's rows at 1M steps matching ``want``; product path first."""
    got = [r for r in rows if r["method"] == "default" and r["steps"] == 1_000_000
           and all(r.get(k) == v for k, v in want.items())]  # fmt: skip
    return sorted(got, key=lambda r: (r["path"] != "product", r.get("pace_s", 0.0) or 0.0))


def _values(row: dict[str, Any], key: str) -> list[float]:
    return [v for v in row.get(key, []) if v is not None]


def _mean_check(target: str, row: dict[str, Any] | None, key: str, floor: float, each: float | None) -> Check:
    """Mean over seeds ≥ ``floor`` (and every seed ≥ ``each``)."""
    if row is None or not _values(row, key):
        return (target, "not run yet", "–")
    vals = _values(row, key)
    mean = sum(vals) / len(vals)
    per_seed = ", ".join(f"{s}: {fmt(v)}" for s, v in zip(row["seeds"], row[key]))
    where = "" if row["path"] == "product" else f", path {row['path']}"
    ok = mean >= floor and (each is None or min(vals) >= each)
    seeds = f"{len(vals)} seed" + ("s" if len(vals) != 1 else "")
    return (target, f"{fmt(mean)} over {seeds} ({per_seed}{where})", _verdict(ok))


def loop_checks(rows: list[dict[str, Any]]) -> list[Check]:
    """The product loop's targets on Hopper-v5 (oracle teacher, 500 labels, 1M steps, five
    seeds unless said), from headline rows; a target needing five seeds is open until
    they ran, unless the seeds so far already decide it."""
    bundled = next(iter(_default_rows(rows, demos="bundled", teacher="oracle", labels=500, path="product")), None)
    checks = [
        _mean_check("final policy: mean ≥ 1.15, every seed ≥ 1.0 (product path, bundled demos)", bundled, "final",
                    1.15, 1.0),
        _mean_check("shipped policy: mean ≥ 1.15, every seed ≥ 1.0", bundled, "shipped", 1.15, 1.0),
    ]  # fmt: skip
    if bundled is not None and _values(bundled, "worst_over_bc"):
        worst = _values(bundled, "worst_over_bc")
        good, n = sum(w >= 0.8 for w in worst), len(worst)
        verdict = _verdict(good >= 4) if good >= 4 or n - good > 1 else f"open ({n} of 5 seeds run)"
        per_seed = ", ".join(fmt(w) for w in worst)
        checks.append(("no collapse: worst round after PPO starts ≥ 0.8 × BC in 4 of 5 seeds",
                       f"{good} of {n} seeds ({per_seed})", verdict))  # fmt: skip
    else:
        checks.append(("no collapse: worst round after PPO starts ≥ 0.8 × BC in 4 of 5 seeds", "not run yet", "–"))
    few = next(iter(_default_rows(rows, demos="few", teacher="oracle", labels=500)), None)
    few_check = _mean_check(
        "the paper's few-demo regime: mean ≥ 1.05, 95 % interval's low end ≥ 1.0", few, "final", 1.05, None
    )
    if few is not None and len(_values(few, "final")) == 1:
        few_check = (few_check[0], few_check[1], "open (one seed: no interval yet)")
    elif few is not None and _values(few, "final"):
        vals = _values(few, "final")
        mean = sum(vals) / len(vals)
        std = (sum((v - mean) ** 2 for v in vals) / len(vals)) ** 0.5
        ci = mean_interval(mean, std, len(vals))
        ok = few_check[2] == _verdict(True) and ci is not None and ci[0] >= 1.0
        few_check = (few_check[0], few_check[1] + (f"; interval {ci[0]:.2f} to {ci[1]:.2f}" if ci else ""),
                     _verdict(ok))  # fmt: skip
    checks.append(few_check)
    mistake = next(iter(_default_rows(rows, teacher="mistake", labels=500)), None)
    checks.append(_mean_check("a mistaken teacher (ε = 0.1): mean ≥ 1.0", mistake, "final", 1.0, None))
    small = next(iter(_default_rows(rows, demos="few", teacher="oracle", labels=100)), None)
    checks.append(_mean_check("100 labels, few demos: mean ≥ 0.9", small, "final", 0.9, None))
    checks.append(_paced_check(rows))
    if bundled is not None and _values(bundled, "cpu_min_at_reference"):
        cpu = _values(bundled, "cpu_min_at_reference")
        mean = sum(cpu) / len(cpu)
        measured = f"{mean:.1f} CPU-min at the reference speed ({fmt(sum(_values(bundled, 'cpu_min')) / len(cpu), 1)} as measured)"
        checks.append(("≤ 20 CPU-min per 1M-step run", measured, _verdict(mean <= 20)))
    else:
        checks.append(("≤ 20 CPU-min per 1M-step run", "not measured", "–"))
    return checks


def _paced_check(rows: list[dict[str, Any]]) -> Check:
    """One product-path run with the teacher at a person's pace (≥ 3 s an answer): its wall
    time and result, and label → reward model latency mean < 15 s, p90 < 30 s."""
    target = "at a person's pace (3 s an answer): label → reward model mean < 15 s, p90 < 30 s"
    paced = [r for r in _default_rows(rows, demos="bundled", teacher="oracle", labels=500, path="product")
             if (r.get("pace_s") or 0.0) >= 3.0 and _values(r, "label_to_model_mean_s")]  # fmt: skip
    if not paced:
        return (target, "not run yet", "–")
    row = paced[0]
    means, p90s = _values(row, "label_to_model_mean_s"), _values(row, "label_to_model_p90_s")
    walls, finals = _values(row, "wall_min"), _values(row, "final")
    measured = (
        f"mean {max(means):.1f} s, p90 {max(p90s):.1f} s (worst seed of {len(means)}); "
        f"final {fmt(sum(finals) / len(finals))}, {fmt(sum(walls) / len(walls), 0) if walls else '–'} min wall a run "
        f"(grid `{row.get('grid', '?')}`)"
    )
    return (target, measured, _verdict(max(means) < 15 and max(p90s) < 30))
