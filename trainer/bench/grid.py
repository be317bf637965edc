"""The grid's definition: a :class:`Cell` (one run), a :class:`GridSpec` (what a results
directory runs, and the order its cells run in, checked before anything starts), the
union of two grids on one directory, and the grid saved there (``grid.json``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from app.contract.budget import first_round_share_for
from app.contract.settings import RETIRED, LearningSettings, describe, preset_values
from trainer.bench.crowd import CROWDS
from trainer.bench.methods import ARCHIVED, METHODS, ON_PRESET, PATHS, REGIMES, TEACHERS, uses_demos, uses_labels


@dataclass(frozen=True)
class Cell:
    env_id: str
    method: str
    regime: str  # "few" | "some" | "none" (no demos)
    teacher: str  # "oracle" | "mistake" | "none" (no labels)
    labels: int  # 0 for methods without labels
    seed: int


@dataclass
class GridSpec:
    """What the grid runs; saved with the results."""

    env_id: str = "Hopper-v5"
    methods: tuple[str, ...] = ("default", "bc_only", "bc_pref", "pref_only", "imitation", "true_reward")
    regimes: tuple[str, ...] = ("few", "some")
    teachers: tuple[str, ...] = ("oracle", "mistake")
    seeds: tuple[int, ...] = (0, 1, 2)
    labels: int = 500
    sweep: tuple[int, ...] = (100, 250, 1000)
    sweep_methods: tuple[str, ...] = ("default", "pref_only", "bc_pref", "imitation")
    steps: int = 1_000_000
    rounds: int = 10
    eval_episodes: int = 10
    overrides: dict[str, Any] = field(default_factory=dict)
    """Settings applied to every run cell (e.g. smaller nets for a quick grid)."""
    path: str = "in-process"
    """Where preference cells run: ``in-process`` (``trainer.run`` with the synthetic
    teacher) or ``product`` (server + worker + the teacher over REST,
    ``trainer.bench.product_cell``). Cells without labels always run in-process."""
    teacher_pace: float = 0.0
    """Product path: seconds the teacher waits before each answer (3: a person's pace)."""

    def check(self) -> None:
        unknown = [m for m in (*self.methods, *self.sweep_methods) if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
        archived = sorted({m for m in (*self.methods, *self.sweep_methods) if m in ARCHIVED})
        if archived:
            raise ValueError(
                f"archived method(s) {', '.join(archived)}: they lost their comparison (trainer/bench/grid_methods.toml says "
                "why); their cells stay in the reports, new ones are not run"
            )
        unknown = [r for r in self.regimes if r not in REGIMES]
        if unknown:
            raise ValueError(f"unknown demo regime(s) {', '.join(unknown)}; choose from {', '.join(REGIMES)}")
        unknown = [t for t in self.teachers if t not in TEACHERS]
        if unknown:
            raise ValueError(f"unknown teacher(s) {', '.join(unknown)}; choose from {', '.join(TEACHERS)}")
        if not self.seeds:
            raise ValueError("the grid needs at least one seed")
        if self.path not in PATHS:
            raise ValueError(f"unknown path {self.path!r}; choose one of {', '.join(PATHS)}")
        crowds = [t for t in self.teachers if t in CROWDS]
        if crowds and self.path != "product":
            raise ValueError(
                f"{', '.join(crowds)}: a crowd labels over REST, on the product path only (--path product)"
            )
        if self.teacher_pace < 0 or (self.teacher_pace > 0 and self.path != "product"):
            raise ValueError("--pace is seconds per answer (0 or more), on the product path only")
        names = set(LearningSettings.model_fields)
        bad = [k for k in self.overrides if k not in names or k in _CELL_FIELDS]
        if bad:
            raise ValueError(f"cannot set {', '.join(bad)}: not a run setting, or one the grid sets per cell")
        try:
            LearningSettings(env_id=self.env_id, **self.overrides)
        except ValidationError as exc:
            raise ValueError(describe(exc)) from None
        for budget in (self.labels, *self.sweep):
            if budget < self.rounds:
                raise ValueError(f"a budget of {budget} labels is fewer than one per round (--rounds {self.rounds})")

    def cells(self) -> list[Cell]:
        """Every cell, in the order they run: the headline comparison (first teacher, first
        regime) seed by seed, so a partial grid already compares every method on it; then
        the other regimes and teachers; then the label sweep."""
        out: list[Cell] = []
        for teacher in self.teachers:
            for regime in self.regimes:
                for seed in self.seeds:
                    for method in self.methods:
                        t = teacher if uses_labels(method) else "none"
                        r = regime if uses_demos(method) else "none"
                        labels = self.labels if uses_labels(method) else 0
                        cell = Cell(self.env_id, method, r, t, labels, seed)
                        if cell not in out:
                            out.append(cell)
        for seed in self.seeds:
            for budget in self.sweep:
                if budget == self.labels:
                    continue
                for method in self.methods:
                    if method not in self.sweep_methods or not uses_labels(method):
                        continue
                    regime = self.regimes[0] if uses_demos(method) else "none"
                    out.append(Cell(self.env_id, method, regime, self.teachers[0], budget, seed))
        return out

    def retired_settings(self, cell: Cell) -> dict[str, Any]:
        """The settings an archived method changed that preflab no longer has
        (``app.contract.settings.RETIRED``): part of its cells' identity only, since their
        configs still hold them and the grid finds those cells by them."""
        return {k: v for k, v in METHODS[cell.method][1].items() if k in RETIRED}

    def run_config(self, cell: Cell) -> LearningSettings:
        base_method, method_overrides = METHODS[cell.method]
        method_overrides = {k: v for k, v in method_overrides.items() if k not in RETIRED}
        teacher, teacher_params = TEACHERS.get(cell.teacher, ("oracle", {}))
        config: dict[str, Any] = dict(
            env_id=cell.env_id,
            method=base_method if base_method != "imitation" else "pref_only",
            teacher=teacher,
            teacher_params=dict(teacher_params),
            labels=cell.labels or self.labels,
            steps=self.steps,
            rounds=self.rounds,
            seed=cell.seed,
            eval_episodes=self.eval_episodes,
            **REGIMES.get(cell.regime, {}),
        )
        on_preset = cell.method in ON_PRESET
        if on_preset:  # the product's preset for this env, as the worker resolves it, then the variant's changes
            preset = {k: v for k, v in preset_values(cell.env_id).items() if k not in _DEMO_FIELDS}
            method_overrides = {**preset, **method_overrides}
        overrides = {**self.overrides, **method_overrides}
        # A method may ask for a least number of labels in round 1; the share that gives
        # it depends on the cell's budget (app.contract.budget.first_round_share_for).
        least = overrides.pop("first_round_min_labels", None) if not on_preset else None
        if least is not None:
            overrides["first_round_labels"] = first_round_share_for(int(least), config["labels"], config["rounds"])
        return LearningSettings(**{**config, **overrides})


_DEMO_FIELDS = {"demo_episodes", "n_demo_segments", "demo_segment_len"}  # the regime's, not the preset's
_CELL_FIELDS = {"env_id", "method", "teacher", "teacher_params", "labels", "steps", "rounds", "seed", "eval_episodes"}


_GRID_LISTS = ("methods", "regimes", "teachers", "seeds", "sweep", "sweep_methods")


def merge_specs(saved: GridSpec, new: GridSpec) -> GridSpec:
    """One results directory holds one budget; a later run may add methods, regimes,
    teachers, seeds or label budgets to it (the union is what the report covers)."""
    differ = [
        k for k in ("env_id", "labels", "steps", "rounds", "eval_episodes", "overrides", "path", "teacher_pace")
        if getattr(saved, k) != getattr(new, k)
    ]  # fmt: skip
    if differ:
        detail = ", ".join(f"{k} {getattr(saved, k)!r} there, {getattr(new, k)!r} asked" for k in differ)
        raise ValueError(f"the results directory holds a grid with other settings ({detail}); pass another --out")

    def union(a: tuple[Any, ...], b: tuple[Any, ...]) -> tuple[Any, ...]:
        return tuple(dict.fromkeys([*a, *b]))

    lists: dict[str, Any] = {k: union(getattr(saved, k), getattr(new, k)) for k in _GRID_LISTS}
    return replace(saved, **lists)


def quick_spec(**kw: Any) -> GridSpec:
    """A grid that finishes in a few minutes on one core: one seed, the oracle, few demos,
    every method, 16k PPO steps in 2 rounds and 40 labels."""
    spec = GridSpec(
        regimes=("few",),
        teachers=("oracle",),
        seeds=(0,),
        labels=40,
        sweep=(),
        steps=16_384,
        rounds=2,
        eval_episodes=3,
        overrides={"value_warmup_timesteps": 2048, "reward_epochs": 20, "bc_updates": 300},
    )
    return replace(spec, **kw)


def load_spec(root: Path, *, known_methods_only: bool = False) -> GridSpec:
    """The grid saved in ``root``. With ``known_methods_only`` (the report), methods this
    version of preflab does not define are left out: a ``bench paper`` started before
    another one added a method to the same directory still writes its report."""
    saved = json.loads((root / "grid.json").read_text())
    for key in ("methods", "regimes", "teachers", "seeds", "sweep", "sweep_methods"):
        saved[key] = tuple(saved[key])
    if known_methods_only:
        for key in ("methods", "sweep_methods"):
            saved[key] = tuple(m for m in saved[key] if m in METHODS)
    return GridSpec(**saved)
