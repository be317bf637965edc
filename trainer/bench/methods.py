"""What the grid can run: its methods (``grid_methods.toml``, as data), demo regimes,
teachers and paths, and which methods take demos or labels."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from trainer.bench.crowd import CROWDS

METHODS_FILE = Path(__file__).with_name("grid_methods.toml")


def _load_methods() -> tuple[
    dict[str, tuple[str, dict[str, Any]]], dict[str, str], dict[str, str], frozenset[str], frozenset[str]
]:
    """The grid's methods, as data (grid_methods.toml): (base method, settings) by name,
    their labels and colours, the archived ones and those on the env's product preset."""
    data = tomllib.loads(METHODS_FILE.read_text())["methods"]
    methods = {name: (m["base"], dict(m.get("set", {}))) for name, m in data.items()}
    preset = frozenset(name for name, m in data.items() if m.get("preset"))
    labels = {name: m.get("label", name) for name, m in data.items()}
    colors = {name: m["color"] for name, m in data.items() if "color" in m}
    archived = frozenset(name for name, m in data.items() if m.get("archived"))
    return methods, labels, colors, archived, preset


# method name → (trainer.run method, settings it changes). "imitation" is the peer;
# "default" and its variants take the env's product preset first (GridSpec.run_config).
METHODS, METHOD_LABELS, METHOD_COLORS, ARCHIVED, ON_PRESET = _load_methods()
# Demo regimes: the LearningSettings settings of the demos BC trains on.
REGIMES: dict[str, dict[str, int]] = {
    "few": {"demo_episodes": 0, "n_demo_segments": 5, "demo_segment_len": 60},  # 5 windows of 60 steps
    "some": {"demo_episodes": 4, "n_demo_segments": 0},  # 4 whole expert episodes
    "bundled": {"demo_episodes": 0, "n_demo_segments": 0},  # every bundled demo (what `preflab up` uses)
}
PATHS = ("in-process", "product")
TEACHERS: dict[str, tuple[str, dict[str, float]]] = {
    "oracle": ("oracle", {}),
    "mistake": ("mistake", {"eps_mistake": 0.1}),
    # Crowds (trainer/bench/crowd.py), product path only: each member its own teacher; the
    # pair is what an in-process run would take (the experiment ignores it).
    **{name: ("oracle", {}) for name in CROWDS},
}
BASELINES = ("sb3_ppo", "sb3_ppo_bc")  # plain SB3 PPO on the true reward (trainer.bench.baseline_ppo)


def uses_demos(method: str) -> bool:
    return METHODS[method][0] not in ("pref_only", "imitation", "sb3_ppo")


def uses_labels(method: str) -> bool:
    """Methods with a teacher and a label budget (the others are one cell per demo regime)."""
    return METHODS[method][0] not in ("bc_only", "true_reward", *BASELINES)
