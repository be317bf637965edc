"""The results pages (``trainer.bench.pages``, ``preflab bench report``): an env's page
compares the default with each baseline (mean, interval, seeds and settings), says "not
run yet" with the command for a missing one, says where a row's settings are not the
default's, and its commands rebuild the very cells it read; the index links every page
and every grid's full report, which lands beside its data."""

from __future__ import annotations

import re
import shlex

import numpy as np
import pytest
from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.bench.grid_support import write_grid
from trainer.bench.grid import GridSpec
from trainer.bench.stats import mean_interval

DEFAULT_FINALS = {0: [1.0, 1.05, 1.10], 1: [0.9, 1.0, 1.20], 2: [0.8, 0.9, 1.00]}
"""The default's normalised return by seed, at rounds 0, 5 and 10 (round 0 is its BC policy)."""


def _grids(results):
    """Hopper: the default on the product path (3 seeds), plain SB3 PPO from scratch in the
    default's in-process grid (2 seeds), preferences only only in a small grid (8 labels,
    2,048 steps), no imitation peer; a Humanoid grid normalised to another expert beside one
    of the current expert."""
    product = GridSpec(methods=("default",), regimes=("bundled",), teachers=("oracle",), seeds=(0, 1, 2), sweep=(),
                       path="product")  # fmt: skip
    write_grid(results, "product", product, {("default", s): v for s, v in DEFAULT_FINALS.items()})
    in_process = GridSpec(methods=("sb3_ppo", "sb3_ppo_bc"), regimes=("bundled",), teachers=("oracle",),
                          seeds=(0, 1), sweep=())  # fmt: skip
    write_grid(results, "default-in-process", in_process, {("sb3_ppo", 0): [0.0, 0.5], ("sb3_ppo", 1): [0.0, 0.7]})
    small = GridSpec(methods=("pref_only",), regimes=("few",), teachers=("oracle",), seeds=(0, 1), labels=8,
                     sweep=(), steps=2048, rounds=2)  # fmt: skip
    write_grid(results, "paper", small, {("pref_only", 0): [0.0, 0.1, 0.2], ("pref_only", 1): [0.0, 0.2, 0.4]})
    humanoid = GridSpec(env_id="Humanoid-v5", methods=("bc_only",), regimes=("some",), teachers=("oracle",),
                        seeds=(0,), sweep=(), steps=4096, rounds=2)  # fmt: skip
    write_grid(results, "paper-humanoid-v5", humanoid, {("bc_only", 0): [0.3]}, expert=5000.0)
    write_grid(results, "paper-humanoid-v5-old", humanoid, {("bc_only", 0): [0.9]}, expert=2000.0)


def _table(page):
    """The page's table as {compared: {column: value}}."""
    lines = [line for line in page.splitlines() if line.startswith("| ")]
    headers = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = ([c.strip() for c in line.strip("|").split("|")] for line in lines[1:])
    return {cells[0]: dict(zip(headers, cells)) for cells in rows}


def _commands(page):
    """Each row's command on the page: {compared: command} (and "… at the default's settings")."""
    out, last = {}, None
    for line in page.split("## Commands")[1].split("## ")[0].splitlines():
        if m := re.match(r"- (.+?): `(.+)`$", line):
            last = m.group(1)
            out[last] = m.group(2)
        elif m := re.match(r"  - at the default's settings \(not run yet\): `(.+)`$", line):
            out[f"{last}, at the default's settings"] = m.group(1)
    return out


@pytest.fixture
def reported(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _grids(tmp_path / "benchmarks" / "results")
    result = CliRunner().invoke(app, ["bench", "report"])
    assert result.exit_code == 0, result.output
    return tmp_path


def test_the_env_page_gives_each_compared_method_its_mean_interval_and_seeds(reported):
    page = (reported / "docs" / "results" / "hopper-v5.md").read_text()
    rows = _table(page)
    default = rows["preflab's default (what `preflab up` runs)"]
    finals = [v[-1] for v in DEFAULT_FINALS.values()]
    lo, hi = mean_interval(float(np.mean(finals)), float(np.std(finals)), 3)
    assert (default["mean"], default["95 % interval"], default["n seeds"]) == ("1.10", f"{lo:.2f} to {hi:.2f}", "3")
    assert default["per seed"] == "0: 1.10, 1: 1.20, 2: 1.00"
    assert (default["grid"], default["path"], default["demos"], default["teacher"], default["labels"],
            default["PPO steps"], default["not as the default"]) == (
        "`product`", "product", "bundled", "oracle", "500", "1,000,000", "–")  # fmt: skip
    ppo = rows["PPO on the true reward, from scratch"]
    assert (ppo["mean"], ppo["n seeds"], ppo["per seed"], ppo["labels"]) == ("0.60", "2", "0: 0.50, 1: 0.70", "–")
    # BC only on the bundled demos is no cell here: the default's round 0 is that row, and it says so.
    bc = rows["BC only"]
    assert (
        bc["method"] == "`default`, round 0" and bc["mean"] == "0.90" and bc["per seed"] == "0: 1.00, 1: 0.90, 2: 0.80"
    )
    assert "round 0 of the default's runs" in bc["not as the default"]
    # One figure: the rows with rounds, per round; BC only as a line.
    svg = (reported / "docs" / "results" / "hopper-v5.svg").read_text()
    assert "](hopper-v5.svg)" in page and svg.startswith("<svg")
    assert svg.count('class="point"') == 3 + 3 + 2  # the default, preferences only (3 rounds), PPO (2 rounds)
    # Hopper's page checks the product loop's targets on the default's seeds ...
    loop = page.split("## The product loop's targets")[1].split("## ")[0]
    assert "- [ ] final policy: mean ≥ 1.15, every seed ≥ 1.0 (product path, bundled demos): 1.10 over" in loop
    assert "- the paper's few-demo regime: mean ≥ 1.05, 95 % interval's low end ≥ 1.0: not run yet" in loop
    # ... and the paper comparison's targets on these rows.
    targets = page.split("## The paper comparison's targets")[1].split("## ")[0]
    assert "- [x] normalised return ≥ 0.9 (final round; the mean over seeds): 1.10" in targets
    assert "- [x] ≥ 1.3× preferences only: 1.10 vs 0.30" in targets and "- [x] above BC only: 1.10 vs 0.90" in targets
    assert "≥ 1.3× the imitation peer: not run" in targets


def test_a_row_with_no_finished_seed_is_not_run_yet_with_the_command_that_runs_it(reported):
    page = (reported / "docs" / "results" / "hopper-v5.md").read_text()
    for compared in ("imitation (peer)", "PPO on the true reward, from the clone of the demos"):
        row = _table(page)[compared]
        assert (row["mean"], row["n seeds"], row["per seed"]) == ("not run yet", "0", "–")
    commands = _commands(page)
    assert commands["imitation (peer)"] == (
        "preflab bench paper --out benchmarks/results/default-in-process --methods imitation --regimes bundled "
        "--teachers oracle --seeds 0,1,2 --sweep '' --setup-peer"
    )
    # Humanoid's default has no grid yet: its command makes one at the default's settings.
    humanoid = (reported / "docs" / "results" / "humanoid-v5.md").read_text()
    assert _table(humanoid)["preflab's default (what `preflab up` runs)"]["mean"] == "not run yet"
    assert _commands(humanoid)["preflab's default (what `preflab up` runs)"] == (
        "preflab bench paper --env Humanoid-v5 --out benchmarks/results/product-humanoid-v5 --path product "
        "--methods default --regimes bundled --teachers oracle --seeds 0,1,2 --sweep ''"
    )
    assert "## The issue's targets" not in humanoid  # they are Hopper's


def test_a_row_at_other_settings_says_which_and_no_other_experts_runs_are_mixed_in(reported):
    page = (reported / "docs" / "results" / "hopper-v5.md").read_text()
    pref = _table(page)["preferences only"]
    assert (pref["labels"], pref["PPO steps"], pref["mean"]) == ("8", "2,048", "0.30")
    assert pref["not as the default"] == "path in-process; 8 labels; 2,048 PPO steps; 2 rounds"
    commands = _commands(page)
    assert "--labels 8" in commands["preferences only"] and "--steps 2048 --rounds 2" in commands["preferences only"]
    assert (
        "--out benchmarks/results/product --path product --methods pref_only"
        in commands["preferences only, at the default's settings"]
    )
    # The Humanoid grid normalised to another expert is named and left out of the table.
    humanoid = (reported / "docs" / "results" / "humanoid-v5.md").read_text()
    bc = _table(humanoid)["BC only"]
    assert (bc["grid"], bc["mean"], bc["not as the default"]) == ("`paper-humanoid-v5`", "0.30", "demos some")
    assert "R_expert = 5000.0" in humanoid
    assert "[`paper-humanoid-v5-old`](../../benchmarks/results/paper-humanoid-v5-old/report.md): left out" in humanoid


def test_each_rows_command_rebuilds_the_cells_the_row_read(reported):
    """Each command, as a dry run, finds the grid's settings and its row's cells finished."""
    page = (reported / "docs" / "results" / "hopper-v5.md").read_text()
    commands = _commands(page)
    for compared, seeds in (("preflab's default (what `preflab up` runs)", 3), ("preferences only", 2),
                            ("PPO on the true reward, from scratch", 2)):  # fmt: skip
        args = shlex.split(commands[compared])
        result = CliRunner().invoke(app, [*args[1:], "--dry-run"])
        assert result.exit_code == 0, result.output
        assert f"grid: {seeds} cells, {seeds} finished, 0 to run" in result.output


def test_the_full_reports_land_beside_their_data_and_the_index_links_everything(reported):
    results = reported / "benchmarks" / "results"
    for name in ("product", "default-in-process", "paper", "paper-humanoid-v5", "paper-humanoid-v5-old"):
        report = (results / name / "report.md").read_text()
        assert f"grid `{name}`" in report.splitlines()[0]
        links = re.findall(r"\]\((figures/[^)]+\.svg)\)", report)
        assert links and all((results / name / link).read_text().startswith("<svg") for link in links)
    assert not list((reported / "docs").glob("results-*"))
    index = (reported / "docs" / "results.md").read_text()
    assert "- [Hopper-v5](results/hopper-v5.md): the default's normalised return 1.10" in index
    assert "- [Humanoid-v5](results/humanoid-v5.md): the default not run yet" in index
    for name in ("product", "default-in-process", "paper", "paper-humanoid-v5", "paper-humanoid-v5-old"):
        assert f"[`{name}`](../benchmarks/results/{name}/report.md)" in index
    page = (reported / "docs" / "results" / "hopper-v5.md").read_text()
    assert "[`product`](../../benchmarks/results/product/report.md)" in page
