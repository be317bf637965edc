"""The report's figures, as SVG files beside it: the learning curves per demo regime and
teacher (the paper's Figure 4), the BC loss (3a), the reward model's loss (3b) and the
final return against the label budget; and an env page's one figure
(:func:`comparison_chart`)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.charts import RefLine, Series, line_chart
from trainer.bench.aggregate import GridData, read_csv, row_complete
from trainer.bench.methods import METHOD_COLORS, METHOD_LABELS, METHODS
from trainer.bench.stats import mean_of, to_float

BC_COLOR = "#B22222"
EXPERT_LINE = RefLine("expert", 1.0, "#000000", "4 3")


def write_plots(data: GridData, out_dir: Path) -> dict[str, str]:
    """SVG figures (the paper's Figures 4, 3a, 3b and a label sweep); name → file name."""
    out_dir.mkdir(parents=True, exist_ok=True)
    charts = [
        *_learning_curves(data),
        ("fig3a_bc_loss", _bc_loss_chart(data)),
        ("fig3b_reward_loss", _reward_loss_chart(data)),
    ]
    sweep = _label_sweep_chart(data)
    if sweep is not None:
        charts.append(("labels_sweep", sweep))
    figures: dict[str, str] = {}
    for name, svg in charts:
        (out_dir / f"{name}.svg").write_text(str(svg))
        figures[name] = f"{name}.svg"
    return figures


def _curve(rows: list[dict[str, Any]], x_key: str) -> tuple[list[tuple[float, float]], list[float]]:
    """Mean ± std over seeds of the normalised return per round."""
    by_round: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        n = to_float(r["normalized_return"])
        x = to_float(r[x_key])
        if n is not None and x is not None:
            by_round[int(r["round"])].append((x, n))
    points, spread = [], []
    for rnd in sorted(by_round):
        xs, ns = zip(*by_round[rnd])
        points.append((float(np.mean(xs)), float(np.mean(ns))))
        spread.append(float(np.std(ns)))
    return points, spread


def _learning_curves(data: GridData) -> list[tuple[str, str]]:
    """Figure 4 for each teacher × demo regime: every method's normalised return per round
    at the headline budget (BC only as a line)."""
    spec = data.spec
    done_rows = [r for r in data.rows if row_complete(data, r)]
    charts: list[tuple[str, str]] = []
    for teacher in spec.teachers:
        for regime in spec.regimes:
            series = []
            refs = [EXPERT_LINE]
            for method in spec.methods:
                rows = [
                    r for r in done_rows
                    if r["method"] == method and int(r["label_budget"]) in (0, spec.labels)
                    and r["regime"] in (regime, "none") and r["teacher"] in (teacher, "none")
                ]  # fmt: skip
                if not rows:
                    continue
                if method == "bc_only":
                    bc = mean_of(to_float(r["normalized_return"]) for r in rows)
                    if bc is not None:
                        refs.append(RefLine("BC only", bc, BC_COLOR, "2 3"))
                    continue
                points, spread = _curve(rows, "env_steps")
                series.append(Series(METHOD_LABELS.get(method, method), points, spread, METHOD_COLORS.get(method)))
            svg = line_chart(
                series, title=f"{spec.env_id}: normalised true return, {regime} demos, {teacher} teacher, "
                f"{spec.labels} labels", x_label="PPO env steps", y_label="normalised return",
                chart_id=f"fig4-{regime}-{teacher}", ref_lines=refs, integer_x=False,
            )  # fmt: skip
            charts.append((f"fig4_{regime}_{teacher}", svg))
    return charts


def _bc_loss_chart(data: GridData) -> str:
    """Figure 3a: the BC loss curve per demo regime (mean over seeds)."""
    series = []
    for regime in data.spec.regimes:
        curves: dict[int, list[float]] = defaultdict(list)
        for cell, directory in data.cells.items():
            if (
                cell.regime != regime
                or METHODS[cell.method][0] not in ("bc_only", "bc_pref")
                or not data.complete[cell]
            ):
                continue
            for r in read_csv(directory / "checkpoints" / "round_000" / "bc_loss.csv"):
                curves[int(r["updates"])].append(float(r["train_loss"]))
        if curves:
            series.append(Series(f"{regime} demos", [(u, float(np.mean(v))) for u, v in sorted(curves.items())]))
    return line_chart(series, title="BC loss (MSE to the demo actions)", x_label="gradient steps",
                      y_label="train loss", chart_id="fig3a")  # fmt: skip


def _reward_loss_chart(data: GridData) -> str:
    """Figure 3b: the reward net's loss after each round's fit (headline budget, first teacher)."""
    spec = data.spec
    series = []
    for method in spec.methods:
        if METHODS[method][0] not in ("bc_pref", "pref_only"):
            continue
        for kind in ("train_loss", "val_loss"):
            per_round: dict[int, list[float]] = defaultdict(list)
            for cell, directory in data.cells.items():
                if cell.method != method or cell.labels != spec.labels or cell.teacher != spec.teachers[0]:
                    continue
                if cell.regime not in (spec.regimes[0], "none") or not data.complete[cell]:
                    continue
                last: dict[int, float] = {}
                for r in read_csv(directory / "reward_fit.csv"):
                    v = to_float(r.get(kind))
                    if v is not None:
                        last[int(r["round"])] = v
                for rnd, v in last.items():
                    per_round[rnd].append(v)
            if per_round:
                label = f"{METHOD_LABELS.get(method, method)}, {'train' if kind == 'train_loss' else 'validation'}"
                series.append(Series(label, [(k, float(np.mean(v))) for k, v in sorted(per_round.items())]))
    return line_chart(series, title="Reward model loss after each round's fit (Bradley-Terry cross-entropy)",
                      x_label="round", y_label="loss", chart_id="fig3b")  # fmt: skip


def _label_sweep_chart(data: GridData) -> str | None:
    """The final normalised return against the label budget (first teacher and regime);
    None for a grid of one budget."""
    spec = data.spec
    budgets = sorted({spec.labels, *spec.sweep})
    if len(budgets) <= 1:
        return None
    series = []
    for method in spec.methods:
        if method not in spec.sweep_methods:
            continue
        pts, spread = [], []
        for s in data.summary:
            if (
                s["method"] == method
                and s["teacher"] == spec.teachers[0]
                and s["regime"] in (spec.regimes[0], "none")
                and s["label_budget"] in budgets
                and s["final_norm_mean"] is not None
            ):
                pts.append((s["label_budget"], s["final_norm_mean"]))
                spread.append(s["final_norm_std"] or 0.0)
        if pts:
            order = np.argsort([p[0] for p in pts])
            series.append(
                Series(
                    METHOD_LABELS.get(method, method),
                    [pts[i] for i in order],
                    [spread[i] for i in order],
                    METHOD_COLORS.get(method),
                )
            )
    return line_chart(series, title="Final normalised return against the number of labels", x_label="labels",
                      y_label="normalised return", chart_id="labels", ref_lines=[EXPERT_LINE])  # fmt: skip


def comparison_chart(
    title: str,
    curves: Sequence[tuple[str, list[dict[str, Any]], str | None]],
    levels: Sequence[tuple[str, float]],
    chart_id: str,
) -> str:
    """An env page's figure: each (label, rounds.csv rows of its finished cells, colour)
    as its normalised return per round, mean over seeds, against PPO env steps; each
    (label, value) of ``levels`` (BC only) and the expert as a dashed line."""
    series = [Series(label, _curve(rows, "env_steps")[0], None, color) for label, rows, color in curves if rows]
    refs = [EXPERT_LINE, *(RefLine(label, value, BC_COLOR, "2 3") for label, value in levels)]
    return line_chart(series, title=title, x_label="PPO env steps", y_label="normalised return (mean over seeds)",
                      chart_id=chart_id, ref_lines=refs, integer_x=False)  # fmt: skip
