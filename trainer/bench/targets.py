"""The report's targets table: issue 5's targets for a BC + preferences method at the
headline budget (return, the learned reward's pick, the ratio to its baselines, labels to
0.8, the dip after PPO starts, CPU time), each measured and met or missed."""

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
