"""Helpers shared by the grid's tests: a tiny grid through the CLI (``preflab bench
paper``), a grid of finished cells written without running anything, its CSV files, its
error messages, and the cell processes running under a results directory."""

from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import asdict

from typer.testing import CliRunner

from preflab.cli import app
from trainer.bench.cells import cell_dir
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
    return CliRunner().invoke(app, ["bench", "paper", "--out", str(out), *TINY, *args])  # the report: OUT/report.md


def flat_text(result) -> str:
    """CLI output with typer's error box (borders, wrapping) flattened."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())


def cell_processes(out):
    """Pids of the `python -m trainer.bench run-cell` processes running a cell under ``out``."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"run-cell" in argv and any(str(out).encode() in a for a in argv) and state != "Z":
            pids.append(int(entry))
    return pids


def first_cell(out, method):
    spec = load_spec(out)
    return next(c for c in spec.cells() if c.method == method)


def write_grid(results, name, spec, finals, *, expert=1010.0, rand=10.0):
    """A grid ``name`` under ``results`` whose cells finished without running anything:
    ``finals`` maps (method, seed) to the normalised return of its rounds (one value per
    round written; the last is the final), at the grid's settings; other cells are absent."""
    root = results / name
    root.mkdir(parents=True)
    (root / "grid.json").write_text(json.dumps(asdict(spec)))
    reference = {"env_id": spec.env_id, "eval_episodes": spec.eval_episodes, "expert_return": expert,
                 "random_return": rand}  # fmt: skip
    (root / "reference.json").write_text(json.dumps(reference))
    for cell in spec.cells():
        norms = finals.get((cell.method, cell.seed))
        if norms is None:
            continue
        directory = cell_dir(root, spec, cell)
        directory.mkdir(parents=True)
        lines = ["round,method,env_steps,labels,true_return_mean,wall_time_s"]
        for i, n in enumerate(norms):
            rnd = round(i * spec.rounds / max(1, len(norms) - 1))
            steps, labels = spec.steps * rnd // spec.rounds, cell.labels * rnd // spec.rounds
            lines.append(f"{rnd},{cell.method},{steps},{labels},{rand + n * (expert - rand)},1.0")
        (directory / "metrics.csv").write_text("\n".join(lines) + "\n")
        (directory / "state.json").write_text(json.dumps({"completed_round": spec.rounds, "done": True}))
    return root
