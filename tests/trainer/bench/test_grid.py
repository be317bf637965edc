"""The grid's definition (``trainer.bench.grid``): the settings it refuses, the cells a
label sweep adds, and the round-1 share a method asks for."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from app.contract.budget import labels_schedule
from app.contract.settings import resolve
from preflab.cli import app
from tests.trainer.bench.grid_support import TINY, flat_text, run_bench
from trainer.bench.grid import Cell, GridSpec


def test_bad_grid_settings_are_refused_with_a_message(tmp_path):
    out = tmp_path / "grid"
    bad = run_bench(out, "--methods", "bc_pref,dagger")
    assert bad.exit_code == 2 and "unknown method(s) dagger" in flat_text(bad)
    bad = run_bench(out, "--sweep-methods", "pref_only,dagger")
    assert bad.exit_code == 2 and "unknown method(s) dagger" in flat_text(bad)
    bad = run_bench(out, "--methods", "bc_pref+rollback")  # lost its comparison: its cells stay, no new ones
    assert bad.exit_code == 2 and "archived method(s) bc_pref+rollback" in flat_text(bad)
    bad = run_bench(out, "--set", "seed=3")
    assert bad.exit_code == 2 and "cannot set seed" in flat_text(bad)
    bad = run_bench(out, "--set", "n_envs=many")
    assert bad.exit_code == 2 and "n_envs: Input should be a valid integer" in flat_text(bad)
    bad = run_bench(out, "--set", "skip_fallen_windows=maybe")
    assert bad.exit_code == 2 and "'maybe' is not true or false" in flat_text(bad)
    bad = run_bench(out, "--env", "Walker2d-v5")  # no bundled demos: said so, with how to get some
    assert bad.exit_code == 2 and "bundles no demos for 'Walker2d-v5'" in flat_text(bad) and "demos collect" in flat_text(bad)
    assert not out.exists()
    # A directory keeps one budget: another --steps is refused, nothing there changes.
    (out).mkdir()
    first = run_bench(out, "--methods", "bc_only")
    assert first.exit_code == 0, first.output
    grid = (out / "grid.json").read_text()
    other = CliRunner().invoke(app, ["bench", "paper", "--out", str(out), *TINY, "--methods", "bc_only", "--steps", "4096"])
    assert other.exit_code == 2 and "other settings" in flat_text(other) and "steps 2048 there" in flat_text(other)
    assert (out / "grid.json").read_text() == grid
    missing = CliRunner().invoke(app, ["bench", "report", "--out", str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "no grid.json" in flat_text(missing)


def test_the_label_sweep_runs_the_methods_asked_for(tmp_path):
    out = tmp_path / "grid"
    listed = run_bench(out, "--methods", "bc_only,default,pref_only", "--sweep", "40,80",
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


def test_set_casts_true_and_false_for_switches():
    from preflab.commands.bench import _parse_set

    got = _parse_set(["skip_fallen_windows=true", "ppo_lr_anneal=False", "bc_std_scaled=0", "n_envs=4"])
    assert got == {"skip_fallen_windows": True, "ppo_lr_anneal": False, "bc_std_scaled": False, "n_envs": 4}

