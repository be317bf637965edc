"""Helpers shared by the grid's tests: a tiny grid through the CLI (``preflab bench
paper``), its CSV files, and its error messages."""

from __future__ import annotations

import csv
import re

from typer.testing import CliRunner

from preflab.cli import app
from trainer.bench.grid import load_spec

TINY = [
    "--regimes", "few", "--teachers", "oracle", "--seeds", "0", "--labels", "8", "--sweep", "", "--steps", "2048",
    "--rounds", "2", "--eval-episodes", "2", "--set", "n_envs=2", "--set", "ppo_n_steps=256",
    "--set", "value_warmup_timesteps=512", "--set", "reward_epochs=5", "--set", "bc_updates=50",
    "--set", "segments_per_round=12",
]  # fmt: skip


def csv_rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def run_bench(out, *args):
    return CliRunner().invoke(app, ["bench", "paper", "--out", str(out), "--doc", str(out / "results.md"), *TINY, *args])


def flat_text(result) -> str:
    """CLI output with typer's error box (borders, wrapping) flattened."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())


def first_cell(out, method):
    spec = load_spec(out)
    return next(c for c in spec.cells() if c.method == method)
