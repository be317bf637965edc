"""The report's diagnostics: where a preference run's return fell from one round to the
next and what the reward model said then, and how far PPO moved the policy per update."""

from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from trainer.bench.aggregate import GridData, read_csv, row_complete
from trainer.bench.grid import Cell
from trainer.bench.markdown import table
from trainer.bench.methods import METHOD_LABELS, METHODS
from trainer.bench.stats import mean_of, to_float
from trainer.loop.rundir import PPO_STATS_FILE


def diagnostics(data: GridData, drop: float = 0.2) -> list[str]:
    """For every seed of the preference methods: the rounds where the normalised return
    fell by more than ``drop`` from the round before, with the learned reward's
    correlation with the true return on that round's segments (the policy before the
    round's PPO) and the reward model's validation accuracy. A high correlation in a
    round whose PPO lost the return points at policy optimisation; a low one at the
    reward model."""
    falls: list[list[Any]] = []
    by_cell: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in data.rows:
        if METHODS.get(r["method"], ("",))[0] in ("bc_pref", "pref_only") and row_complete(data, r):
            by_cell[(r["method"], r["regime"], r["teacher"], r["label_budget"], r["seed"])].append(r)
    for key, rows in sorted(by_cell.items(), key=lambda kv: (str(kv[0][0]), str(kv[0]))):
        rows.sort(key=lambda r: int(r["round"]))
        for prev, cur in itertools.pairwise(rows):
            a, b = to_float(prev["normalized_return"]), to_float(cur["normalized_return"])
            if a is not None and b is not None and a - b > drop:
                kl = _ppo_stats(data, cur).get(int(cur["round"]), {}).get("approx_kl")
                falls.append([METHOD_LABELS.get(key[0], key[0]), key[1], key[2], key[3], key[4], cur["round"], a, b,
                              to_float(cur.get("return_corr")), to_float(cur.get("reward_val_acc")), to_float(kl)])  # fmt: skip
    if not falls:
        return [f"No finished preference run lost more than {drop} of normalised return from one round to the next."]
    corr = [f[8] for f in falls if f[8] is not None]
    high = sum(1 for c in corr if c >= 0.8)
    lines = [
        f"Rounds in which the normalised return fell by more than {drop} (corr: the learned reward's Pearson "
        "correlation with the true return on the segments the round was labelled on, i.e. the policy before the "
        "fall; val acc: the reward model's held-out accuracy after the round's fit; KL: the approximate KL "
        "divergence of the round's last PPO update, where recorded).",
        "",
        table(
            ["method", "demos", "teacher", "labels", "seed", "round", "before", "after", "corr", "val acc", "KL"], falls
        ),
        "",
    ]
    if corr:
        lines.append(
            f"In {high} of these {len(corr)} falls the learned reward still ranked the policy's own segments well "
            f"(corr ≥ 0.8): " + ("most falls happened while the reward model was right about the policy it was "
                                 "fitted on, so they come from PPO moving the policy, not from a wrong reward on it."
                                 if high * 2 > len(corr) else
                                 "most falls came with a reward model that ranked the policy's segments poorly.")
        )  # fmt: skip
    return lines


def _ppo_stats(data: GridData, row: dict[str, Any]) -> dict[int, dict[str, str]]:
    """Round → the last PPO update's statistics (``ppo_stats.csv``; runs made before it
    was recorded have none)."""
    directory = data.cells.get(
        Cell(row["env_id"], row["method"], row["regime"], row["teacher"], int(row["label_budget"]), int(row["seed"]))
    )
    if directory is None:
        return {}
    return {int(r["round"]): r for r in read_csv(directory / PPO_STATS_FILE)}


def ppo_update_table(data: GridData) -> list[str]:
    """Per method: how large the PPO updates were (``ppo_stats.csv`` of finished cells).

    SB3's approximate KL and clip fraction of each round's last update; healthy PPO runs
    keep the KL near 0.01-0.02 and clip 10-20 % of samples."""
    groups: dict[tuple, list[dict[int, dict[str, str]]]] = defaultdict(list)
    for cell, directory in data.cells.items():
        if data.complete.get(cell) and (directory / PPO_STATS_FILE).exists():
            stats = {int(r["round"]): r for r in read_csv(directory / PPO_STATS_FILE)}
            groups[(cell.method, cell.regime, cell.teacher, cell.labels)].append(stats)
    if not groups:
        return ["No finished cell recorded PPO statistics (`ppo_stats.csv`; cells older than it have none)."]
    order = {m: i for i, m in enumerate(data.spec.methods)}
    rows = []
    for key in sorted(groups, key=lambda k: (order.get(k[0], 99), str(k))):
        runs = groups[key]

        def per_run(
            name: str, how: Callable[[list[float]], float], runs: list[dict[int, dict[str, str]]] = runs
        ) -> float | None:
            values = []
            for stats in runs:
                xs = [v for v in (to_float(r.get(name)) for r in stats.values()) if v is not None]
                if xs:
                    values.append(how(xs))
            return mean_of(values)

        final_std = mean_of(to_float(stats[max(stats)].get("std")) for stats in runs if stats)
        rows.append([
            METHOD_LABELS.get(key[0], key[0]), key[1], key[2], key[3] or "–", len(runs),
            per_run("approx_kl", lambda xs: float(np.median(xs))), per_run("approx_kl", max),
            per_run("clip_fraction", lambda xs: float(np.mean(xs))), final_std,
        ])  # fmt: skip
    return [
        "SB3's statistics of each round's last PPO update (`ppo_stats.csv`): approximate KL divergence between the "
        "policy that collected the roll-out and the updated one (median and maximum over rounds, mean over seeds), "
        "the share of samples whose probability ratio was clipped, and the action noise (std) after the last round. "
        "Healthy PPO runs keep the KL near 0.01-0.02 and clip 10-20 % of samples.",
        "",
        table(
            ["method", "demos", "teacher", "labels", "seeds", "median KL", "max KL", "clip fraction", "final std"], rows
        ),
    ]
