"""The results pages a newcomer reads first, written with the full reports by
``preflab bench report``: one short page per env (``docs/results/<env>.md``) with
preflab's default, what ``preflab up`` runs, against BC only, preferences only, plain PPO
on the true reward and the imitation peer, in one table that gives each row's settings,
one figure and the commands that reproduce each row; and the index (``docs/results.md``),
one line per env page and one per grid's full report (``benchmarks/results/<grid>/report.md``).

A row is the best-matching group of finished cells among the env's grids: at the
default's settings where one is, else the nearest, whose column "not as the default"
says what differs; a row with no finished seed anywhere is "not run yet", with the
command that runs it. Nothing on a page is typed in by hand.
"""

from __future__ import annotations

import json
import os
import shlex
from collections import Counter
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from trainer.bench.aggregate import GridData, aggregate, row_complete
from trainer.bench.figures import comparison_chart
from trainer.bench.grid import GridSpec, load_spec
from trainer.bench.headline import headline_rows, write_headline_rows
from trainer.bench.markdown import fmt, table
from trainer.bench.methods import BASELINES, METHOD_COLORS, METHODS, uses_demos, uses_labels
from trainer.bench.report import report_path, write_report
from trainer.bench.stats import mean_interval
from trainer.bench.targets import loop_checks, target_checks

HEADLINE_ENV = "Hopper-v5"
"""The env whose page carries the issue's targets (trainer.bench.targets), and comes first."""

DEFAULT = GridSpec(methods=("default",), regimes=("bundled",), teachers=("oracle",), sweep=(), path="product")
"""What ``preflab up`` runs, as a grid: the env's preset on every bundled demo, the
oracle teacher, the grid's default budget (labels, PPO steps, rounds), on the product path."""

GRID_OF = {"product": "product", "in-process": "default-in-process"}
"""Where a row that has not run goes, by its path: the grids at the default's settings
(Hopper's names; another env's get ``-<env>``, as ``preflab bench paper`` names them)."""


@dataclass(frozen=True)
class Compared:
    """A row of an env page: what it stands for, the grid methods that count as it (the
    first found), and its part in the targets (trainer.bench.targets's method names)."""

    label: str
    short: str  # the figure's legend
    methods: tuple[str, ...]
    targets_as: str | None = None


COMPARED = (
    Compared("preflab's default (what `preflab up` runs)", "preflab's default", ("default",), "default"),
    Compared("BC only", "BC only", ("bc_only",), "bc_only"),
    Compared("preferences only", "preferences only", ("pref_only", "pref_only+lowlr"), "pref_only"),
    Compared("PPO on the true reward, from scratch", "PPO, from scratch", ("sb3_ppo",)),
    Compared("PPO on the true reward, from the clone of the demos", "PPO, from the clone", ("sb3_ppo_bc",)),
    Compared("imitation (peer)", "imitation (peer)", ("imitation",), "imitation"),
)


@dataclass
class Grid:
    """A results directory and its aggregate (each grid is read once)."""

    root: Path
    data: GridData

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def spec(self) -> GridSpec:
        return self.data.spec

    @cached_property
    def seed_rows(self) -> list[dict[str, Any]]:
        """Its rows of ``benchmarks/headline.json``: each finished group's values per seed."""
        return headline_rows(self.data, self.root)

    @property
    def reference(self) -> tuple[Any, Any]:
        return self.data.ref.get("expert_return"), self.data.ref.get("random_return")


def load_grids(results: Path) -> list[Grid]:
    """Every grid under ``results`` (a folder with a ``grid.json``), aggregated."""
    grids = []
    for path in sorted(results.glob("*/grid.json")):
        grids.append(Grid(path.parent, aggregate(load_spec(path.parent, known_methods_only=True), path.parent)))
    return grids


def page_path(pages: Path, env_id: str) -> Path:
    """An env's page in the folder ``pages``: ``hopper-v5.md``."""
    return pages / f"{env_id.lower()}.md"


def write_results(results: Path, index: Path, headline: Path) -> list[Path]:
    """Every grid's full report beside its data, one page per env in the folder named
    after ``index`` (``docs/results/`` for ``docs/results.md``), the index, and
    ``headline``; the files written."""
    grids = load_grids(results)
    if not grids:
        raise FileNotFoundError(f"no grid under {results} (no */grid.json)")
    reports = [write_report(g.root, report_path(g.root), data=g.data) for g in grids]
    envs = sorted({g.spec.env_id for g in grids}, key=lambda env: (env != HEADLINE_ENV, env))
    pages = [write_env_page(env, grids, page_path(index.with_suffix(""), env), results) for env in envs]
    write_index(index, pages, grids)
    write_headline_rows([r for g in grids for r in g.seed_rows], headline)
    return [*reports, *(p.path for p in pages), index, headline]


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Settings:
    """What a row ran with, as far as it changes the result."""

    path: str
    demos: str
    teacher: str
    labels: int
    steps: int | None  # None: no PPO (BC only)
    rounds: int | None
    overrides: str = "{}"  # the grid's --set, as sorted JSON
    pace: float = 0.0


def _own_settings(method: str) -> bool:
    """Whether the grid's --set and path reach this method's cells (not the peer's, not plain SB3's)."""
    return method != "imitation" and METHODS[method][0] not in BASELINES


def _path(method: str, grid_path: str) -> str:
    return grid_path if uses_labels(method) and _own_settings(method) else "in-process"


def wanted(method: str) -> Settings:
    """The settings at which ``method`` compares with the default without a caveat."""
    labels = uses_labels(method)
    ppo = METHODS[method][0] != "bc_only"
    return Settings(
        path=_path(method, DEFAULT.path),
        demos=DEFAULT.regimes[0] if uses_demos(method) else "none",
        teacher=DEFAULT.teachers[0] if labels else "none",
        labels=DEFAULT.labels if labels else 0,
        steps=DEFAULT.steps if ppo else None,
        rounds=DEFAULT.rounds if ppo else None,
    )


def group_settings(spec: GridSpec, s: dict[str, Any]) -> Settings:
    """The settings of a summary row ``s`` of the grid ``spec``."""
    method = s["method"]
    own = _own_settings(method)
    ppo = METHODS[method][0] != "bc_only"
    return Settings(
        path=_path(method, spec.path),
        demos=s["regime"],
        teacher=s["teacher"],
        labels=int(s["label_budget"]),
        steps=spec.steps if ppo else None,
        rounds=spec.rounds if ppo else None,
        overrides=json.dumps(spec.overrides, sort_keys=True) if own else "{}",
        pace=spec.teacher_pace if own and uses_labels(method) else 0.0,
    )


def differences(got: Settings, want: Settings) -> list[str]:
    """What in ``got`` is not ``want``, as the page says it."""
    out = []
    if got.path != want.path:
        out.append(f"path {got.path}")
    if got.demos != want.demos:
        out.append(f"demos {got.demos}")
    if got.teacher != want.teacher:
        out.append(f"teacher {got.teacher}")
    if got.labels != want.labels:
        out.append(f"{got.labels} labels")
    if got.steps != want.steps:
        out.append(f"{got.steps:,} PPO steps" if got.steps else "no PPO")
    if got.rounds != want.rounds and got.rounds:
        out.append(f"{got.rounds} rounds")
    if got.overrides != want.overrides:
        sets = json.loads(got.overrides)
        out.append("sets " + ", ".join(f"{k}={json.dumps(v)}" for k, v in sets.items()))
    if got.pace != want.pace:
        out.append(f"teacher {got.pace:g} s per answer")
    return out


# ---------------------------------------------------------------------------------- rows
@dataclass
class Row:
    """One row of an env page."""

    compared: Compared
    method: str  # the grid method
    settings: Settings
    values: dict[int, float | None] = field(default_factory=dict)  # seed → final normalised return
    grid: str = "–"
    summary: dict[str, Any] | None = None
    rounds: list[dict[str, Any]] = field(default_factory=list)  # its finished cells' rounds (the figure)
    notes: list[str] = field(default_factory=list)
    command: str = ""
    at_default: str | None = None  # the command at the default's settings, where the row is not at them
    level: bool = False  # drawn as a line (BC only: one policy)
    round_zero: bool = False  # the default's round 0 stands for BC only

    @property
    def shown(self) -> str:
        return f"`{self.method}`" + (", round 0" if self.round_zero else "")

    @property
    def finished(self) -> list[float]:
        return [v for v in self.values.values() if v is not None]

    @property
    def mean(self) -> float | None:
        return float(np.mean(self.finished)) if self.finished else None

    @property
    def interval(self) -> tuple[float, float] | None:
        vals = self.finished
        return mean_interval(self.mean, float(np.std(vals)) if vals else None, len(vals))


def _grid_name(base: str, env_id: str) -> str:
    return base if env_id == HEADLINE_ENV else f"{base}-{env_id.lower()}"


def bench_command(
    spec: GridSpec, out: Path, method: str, demos: str, teacher: str, labels: int, seeds: list[int]
) -> str:
    """The ``preflab bench paper`` line that runs (or resumes) these cells in the grid
    ``spec`` saved in ``out``: its settings where they are not the command's defaults."""
    base = GridSpec()
    args = ["preflab", "bench", "paper"]
    if spec.env_id != base.env_id:
        args += ["--env", spec.env_id]
    args += ["--out", str(out)]
    if spec.path != base.path:
        args += ["--path", spec.path]
    if spec.teacher_pace:
        args += ["--pace", f"{spec.teacher_pace:g}"]
    args += ["--methods", method, "--regimes", demos if demos != "none" else spec.regimes[0]]
    args += ["--teachers", teacher if teacher != "none" else spec.teachers[0]]
    args += ["--seeds", ",".join(map(str, sorted(seeds)))]
    if spec.labels != base.labels:
        args += ["--labels", str(spec.labels)]
    if uses_labels(method) and labels != spec.labels:
        args += ["--sweep", str(labels), "--sweep-methods", method]
    else:
        args += ["--sweep", ""]
    for flag, key in (("--steps", "steps"), ("--rounds", "rounds"), ("--eval-episodes", "eval_episodes")):
        if getattr(spec, key) != getattr(base, key):
            args += [flag, str(getattr(spec, key))]
    for key, value in spec.overrides.items():
        args += ["--set", f"{key}={value if isinstance(value, str) else json.dumps(value)}"]
    if method == "imitation":
        args.append("--setup-peer")  # its own venv, built where it is missing
    return " ".join(shlex.quote(a) for a in args)


def _to_run(compared: Compared, env_id: str, results: Path, seeds: list[int]) -> tuple[Settings, str]:
    """A row's settings and command at the default's settings, in the grid that holds them."""
    method = compared.methods[0]
    want = wanted(method)
    grid_path = DEFAULT.path if want.path == "product" else "in-process"
    spec = replace(DEFAULT, env_id=env_id, path=grid_path)
    out = results / _grid_name(GRID_OF[grid_path], env_id)
    return want, bench_command(spec, out, method, want.demos, want.teacher, want.labels, seeds)


def _candidates(compared: Compared, grids: list[Grid]) -> list[tuple[tuple[Any, ...], Grid, dict[str, Any]]]:
    """Every finished group of ``compared``'s methods, nearest the default's settings first
    (then the method's order, the most seeds, the grid's name)."""
    out = []
    for g in grids:
        for s in g.data.summary:
            if s["method"] not in compared.methods:
                continue
            diffs = differences(group_settings(g.spec, s), wanted(s["method"]))
            key = (len(diffs), compared.methods.index(s["method"]), -int(s["seeds"]), g.name)
            out.append((key, g, s))
    return sorted(out, key=lambda c: c[0])


def _group_row(compared: Compared, g: Grid, s: dict[str, Any]) -> Row:
    """The row of the summary group ``s`` of grid ``g``."""
    method, regime, teacher, labels = s["method"], s["regime"], s["teacher"], int(s["label_budget"])
    settings = group_settings(g.spec, s)
    seeds = next(
        r
        for r in g.seed_rows
        if (r["method"], r["demos"], r["teacher"], r["labels"]) == (method, regime, teacher, labels)
    )
    rounds = [
        r for r in g.data.rows
        if (r["method"], r["regime"], r["teacher"], int(r["label_budget"])) == (method, regime, teacher, labels)
        and row_complete(g.data, r)
    ]  # fmt: skip
    return Row(
        compared, method, settings, dict(zip(seeds["seeds"], seeds["final"])), g.name, s, rounds,
        differences(settings, wanted(method)),
        bench_command(g.spec, g.root, method, regime, teacher, labels, list(seeds["seeds"])),
        level=METHODS[method][0] == "bc_only",
    )  # fmt: skip


def _round_zero_row(compared: Compared, default: Row) -> Row:
    """BC only as the default's round 0 (its BC policy, before any label or PPO step)."""
    by_seed: dict[int, float | None] = {}
    for r in default.rounds:
        if int(r["round"]) == 0:
            value = r["normalized_return"]
            by_seed[int(r["seed"])] = float(value) if value not in ("", None) else None
    settings = replace(default.settings, teacher="none", labels=0, steps=None, rounds=None, pace=0.0)
    note = "round 0 of the default's runs (its BC policy): BC only on these demos is no cell of its own"
    return Row(compared, default.method, settings, by_seed, default.grid, None, [], [note], default.command,
               level=True, round_zero=True)  # fmt: skip


def page_rows(env_id: str, grids: list[Grid], results: Path) -> list[Row]:
    """The page's rows, in :data:`COMPARED`'s order, from ``grids`` (those of one reference)."""
    rows: list[Row] = []
    default: Row | None = None
    for compared in COMPARED:
        found = _candidates(compared, grids)
        if compared.methods == ("default",):
            found = [c for c in found if c[0][0] == 0]  # the default is its settings, nothing near them
        exact = bool(found) and found[0][0][0] == 0
        if compared.methods == ("bc_only",) and not exact and default is not None:
            rows.append(_round_zero_row(compared, default))
            continue
        seeds = sorted(default.values) if default is not None else list(DEFAULT.seeds)
        if found:
            row = _group_row(compared, *found[0][1:])
            if row.notes:
                row.at_default = _to_run(compared, env_id, results, seeds)[1]
        else:
            settings, command = _to_run(compared, env_id, results, seeds)
            row = Row(compared, compared.methods[0], settings, command=command)
        if compared.methods == ("default",) and found:
            default = row
        rows.append(row)
    return rows


def _reference(env_id: str, grids: list[Grid]) -> tuple[tuple[Any, Any], list[Grid], list[Grid]]:
    """The page's normalisation (expert and random returns) and the env's grids that share
    it, and those left out: that of the grid holding the default where one does, else the
    one most of the env's grids share."""
    mine = [g for g in grids if g.spec.env_id == env_id]
    holders = [g for g in mine if any(c[0][0] == 0 for c in _candidates(COMPARED[0], [g]))]
    ref = holders[0].reference if holders else Counter(g.reference for g in mine).most_common(1)[0][0]
    return ref, [g for g in mine if g.reference == ref], [g for g in mine if g.reference != ref]


# ---------------------------------------------------------------------------------- page
TABLE_HEADERS = ["compared", "method", "grid", "path", "demos", "teacher", "labels", "PPO steps", "n seeds",
                 "mean", "95 % interval", "per seed", "not as the default"]  # fmt: skip


def _table_row(row: Row) -> list[Any]:
    s = row.settings
    if not row.values:
        result: list[Any] = [0, "not run yet", "–", "–"]
    else:
        ci = row.interval
        result = [len(row.finished), row.mean, f"{ci[0]:.2f} to {ci[1]:.2f}" if ci else "– (one seed)",
                  ", ".join(f"{seed}: {fmt(v)}" for seed, v in sorted(row.values.items()))]  # fmt: skip
    return [row.compared.label, row.shown, f"`{row.grid}`" if row.grid != "–" else "–", s.path, s.demos,
            s.teacher if s.teacher != "none" else "–", s.labels or "–", f"{s.steps:,}" if s.steps else "–",
            *result, "; ".join(row.notes) or "–"]  # fmt: skip


def _target_lines(env_id: str, rows: list[Row]) -> list[str]:
    """The issue's targets (trainer.bench.targets) on the default's row, held against the
    page's other rows whatever their settings (the table says them)."""
    summary: list[dict[str, Any]] = []
    for row in rows:
        role = row.compared.targets_as
        if role is None or not row.values:
            continue
        labels = DEFAULT.labels if uses_labels(role) else 0
        base = row.summary or {"final_norm_mean": row.mean, "seeds": len(row.finished)}
        summary.append(dict(base, method=role, regime=DEFAULT.regimes[0],
                            teacher=DEFAULT.teachers[0] if labels else "none", label_budget=labels))  # fmt: skip
    spec = replace(DEFAULT, env_id=env_id)
    return _checklist(target_checks(GridData(spec, {}, [], summary, {}, {}), "default"))


def _checklist(checks: list[tuple[str, str, str]]) -> list[str]:
    """(target, measured, verdict) as a markdown checklist: [x] met, [ ] missed, no box otherwise."""
    lines = []
    for target, measured, verdict in checks:
        plain = verdict.replace("**", "")
        box = "[x] " if plain.startswith("met") else "[ ] " if plain.startswith("missed") else ""
        extra = plain.removeprefix("met").removeprefix("missed").strip()
        extra = extra if extra not in ("", "–", "reported") else ""
        lines.append(
            f"- {box}{target}: {measured}" + (f" {extra}" if extra.startswith("(") else f" ({extra})" if extra else "")
        )
    return lines


def _report_lines(grids: list[Grid], page: Path) -> list[str]:
    out = []
    for g in grids:
        link = os.path.relpath(report_path(g.root), page.parent)
        done = sum(g.data.complete.values())
        out.append(f"- [`{g.name}`]({link}): {len(g.spec.methods)} methods, {g.spec.steps:,} PPO steps, "
                   f"{done} of {len(g.data.complete)} cells finished")  # fmt: skip
    return out


def env_page_lines(env_id: str, grids: list[Grid], page: Path, results: Path) -> tuple[list[str], str, list[Row]]:
    """The page of ``env_id`` as lines, its figure's SVG (written beside it) and its rows."""
    ref, used, left_out = _reference(env_id, grids)
    rows = page_rows(env_id, used, results)
    default = rows[0]
    expert, rand = ref
    episodes = next((g.data.ref.get("eval_episodes") for g in used), DEFAULT.eval_episodes)
    where = f"grid `{default.grid}`" if default.values else "its grid is not run yet"
    lines = [
        f"# Results on {env_id}",
        "",
        f"Generated by `preflab bench report` from the grids under `{results}`; do not edit by hand, rerun the command.",
        "",
        f"**What is compared.** preflab's default, what `preflab up` runs ({where}): BC on every bundled demo, then "
        f"{DEFAULT.rounds} rounds of preferences from the oracle teacher (the higher true return wins; "
        f"{DEFAULT.labels} labels in all) and PPO on the learned reward ({DEFAULT.steps:,} env steps), through the "
        "server, the worker and the REST API (path `product`); against BC only, preferences only (no demos), plain "
        "SB3 PPO on the env's true reward from scratch and from a clone of the demos (the fair ceiling, no labels), "
        "and the `imitation` library's preference learner (the peer). **How it is normalised.** Each value is one "
        "seed's true return after its last round as (R − R_random) / (R_expert − R_random): 0 is uniform random "
        f"actions, 1 the expert who made the bundled demos (R_expert = {fmt(expert, 1)}, R_random = {fmt(rand, 1)}, "
        f"over the same {episodes} evaluation episodes). The mean is over seeds, with its 95 % interval (Student's "
        "t; none for one seed). Columns path to PPO steps are each row's settings; the last one says where they "
        "are not the default's.",
        "",
        table(TABLE_HEADERS, [_table_row(r) for r in rows]),
        "",
    ]
    if env_id == HEADLINE_ENV:
        lines += ["## The product loop's targets", "",
                  "The default as users run it (`benchmarks/headline.json`'s rows; oracle teacher, 1M PPO steps):", ""]  # fmt: skip
        lines += _checklist(loop_checks([r for g in grids for r in g.seed_rows if r["env"] == env_id])) + [""]
        lines += ["## The paper comparison's targets", "", "The default's row held against the rows above:", ""]
        lines += _target_lines(env_id, rows) + [""]
    caption = (f"{env_id}: the normalised true return per round, mean over seeds, of the rows above that have "
               "rounds; dotted: BC only; dashed: the expert (1.0).")  # fmt: skip
    curves = [(r.compared.short, r.rounds, METHOD_COLORS.get(r.method))
              for r in rows if not r.level and r.rounds]  # fmt: skip
    levels = [(r.compared.short, r.mean) for r in rows if r.level and r.mean is not None]
    svg = comparison_chart(f"{env_id}: normalised true return per round", curves, levels, f"env-{env_id.lower()}")
    lines += ["## Per round", "", f"![{caption}]({page.stem}.svg)", "", f"*{caption}*", ""]
    lines += ["## Commands", "", "Each row again (a grid resumes: its finished cells are skipped):", ""]
    for r in rows:
        if r.round_zero:
            lines.append(f"- {r.compared.label}: the default's runs (their round 0), the line above")
            continue
        lines.append(f"- {r.compared.label}: `{r.command}`")
        if r.at_default:
            lines.append(f"  - at the default's settings (not run yet): `{r.at_default}`")
    lines += ["", "## Full reports", "", "Every method, round and diagnostic of each grid of this env:", ""]
    lines += _report_lines(used, page)
    for g in left_out:
        lines.append(f"- [`{g.name}`]({os.path.relpath(report_path(g.root), page.parent)}): left out of the table, "
                     f"normalised to another expert (R_expert = {fmt(g.reference[0], 1)})")  # fmt: skip
    return lines, svg, rows


@dataclass
class EnvPage:
    """An env's page as written: where, and the default's row (the index quotes it)."""

    env_id: str
    path: Path
    default: Row


def write_env_page(env_id: str, grids: list[Grid], page: Path, results: Path) -> EnvPage:
    """Write ``env_id``'s page ``page`` and its figure beside it (``<page>.svg``)."""
    lines, svg, rows = env_page_lines(env_id, grids, page, results)
    page.parent.mkdir(parents=True, exist_ok=True)
    page.with_suffix(".svg").write_text(svg)
    page.write_text("\n".join(lines) + "\n")
    return EnvPage(env_id, page, rows[0])


def _headline_text(row: Row) -> str:
    """The default's result in a few words: its mean, interval and seeds."""
    if not row.values:
        return "the default not run yet"
    ci = row.interval
    spread = f", 95 % interval {ci[0]:.2f} to {ci[1]:.2f}" if ci else ""
    n = len(row.finished)
    return f"the default's normalised return {fmt(row.mean)}{spread} over {n} seed{'s' if n != 1 else ''}"


def write_index(index: Path, pages: list[EnvPage], grids: list[Grid]) -> Path:
    """``docs/results.md``: one line per env page and one per grid's full report."""
    lines = [
        "# Results",
        "",
        "Generated by `preflab bench report`; do not edit by hand, rerun the command.",
        "",
        "One page per env: preflab's default against BC only, preferences only, plain PPO on the true reward and "
        "the imitation peer, in one table with each row's settings:",
        "",
    ]
    for page in pages:
        lines.append(f"- [{page.env_id}]({os.path.relpath(page.path, index.parent)}): {_headline_text(page.default)}")
    lines += ["", "The full reports, one per grid, beside their data (every method, round and diagnostic):", ""]
    for g in grids:
        done = sum(g.data.complete.values())
        lines.append(f"- [`{g.name}`]({os.path.relpath(report_path(g.root), index.parent)}): {g.spec.env_id}, "
                     f"{len(g.spec.methods)} methods, {g.spec.steps:,} PPO steps, {done} of {len(g.data.complete)} "
                     "cells finished")  # fmt: skip
    index.parent.mkdir(parents=True, exist_ok=True)
    index.write_text("\n".join(lines) + "\n")
    return index
