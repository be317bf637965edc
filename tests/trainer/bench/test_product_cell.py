"""A cell on the product path (``trainer.bench.product_cell``): the real server, worker
and teacher, read like a run, and its line in ``benchmarks/headline.json``."""

from __future__ import annotations

import json

import pytest

from tests.trainer.bench.grid_support import csv_rows, flat_text, run_bench
from trainer.bench.cells import cell_dir
from trainer.bench.grid import Cell, load_spec


@pytest.mark.slow
def test_a_product_path_cell_runs_the_server_worker_and_teacher_and_reads_like_a_run(tmp_path):
    """`--path product`: the cell is a real server, the worker and the oracle labelling
    over REST; its directory is an ordinary run directory (the report reads it) holding
    exactly the label budget, and it runs the env's product preset."""
    out = tmp_path / "product"
    result = run_bench(out, "--methods", "default", "--regimes", "bundled", "--path", "product")
    assert result.exit_code == 0, result.output
    spec = load_spec(out)
    cell = Cell("Hopper-v5", "default", "bundled", "oracle", 8, 0)
    directory = cell_dir(out, spec, cell)
    assert [r["round"] for r in csv_rows(directory / "metrics.csv")] == ["0", "1", "2"]
    labels = csv_rows(directory / "labels.csv")
    assert len(labels) == 8 and {r["round"] for r in labels} == {"1", "2"}  # 4 a round, none beyond the budget
    assert (directory / "preflab.db").exists() and list((directory / "clips").rglob("*.mp4"))
    saved = json.loads((directory / "config.json").read_text())
    assert saved["fallen_learned_reward"] == -3.0 and saved["ppo_lr"] == 1e-4 and saved["n_demo_segments"] == 0
    shipped = json.loads((directory / "best_policy.json").read_text())["round"]
    assert shipped == json.loads((directory / "selection.json").read_text())["ppo_reward_pick"]["round"]
    assert any(r["method"] == "default" for r in csv_rows(out / "rounds.csv"))
    # The machine-readable summary: one value per seed, on the path it ran.
    from trainer.bench.headline import write_headline

    rows = json.loads(write_headline([out], tmp_path / "headline.json").read_text())["rows"]
    assert [(r["env"], r["path"], r["demos"], r["labels"], r["seeds"]) for r in rows] == [
        ("Hopper-v5", "product", "bundled", 8, [0])
    ]
    assert len(rows[0]["final"]) == len(rows[0]["shipped"]) == len(rows[0]["cpu_min"]) == 1
    # The same grid started again finds the cell done; an in-process grid may not share the directory.
    again = run_bench(out, "--methods", "default", "--regimes", "bundled", "--path", "product")
    assert again.exit_code == 0 and "0 to run" in again.output
    other = run_bench(out, "--methods", "default", "--regimes", "bundled")
    assert other.exit_code == 2 and "path" in flat_text(other)

