"""The fair ceiling (``trainer.bench.baseline_ppo``): plain SB3 PPO cells, from scratch
and from a clone."""

from __future__ import annotations

import json

from tests.trainer.bench.grid_support import csv_rows, run_bench
from trainer.bench.cells import cell_dir
from trainer.bench.grid import Cell, load_spec


def test_the_fair_ceiling_is_plain_sb3_ppo_from_scratch_and_from_a_clone(tmp_path):
    """`sb3_ppo` and `sb3_ppo_bc`: SB3's PPO with common MuJoCo settings on the true
    reward, evaluated like every run, read by the report like any cell."""
    out = tmp_path / "ceiling"
    result = run_bench(out, "--methods", "sb3_ppo,sb3_ppo_bc", "--regimes", "some", "--steps", "4096")
    assert result.exit_code == 0, result.output
    rounds = csv_rows(out / "rounds.csv")
    by_method = {m: [r for r in rounds if r["method"] == m] for m in ("sb3_ppo", "sb3_ppo_bc")}
    assert {m: [r["round"] for r in rs] for m, rs in by_method.items()} == {"sb3_ppo": ["0", "1", "2"], "sb3_ppo_bc": ["0", "1", "2"]}
    assert [int(r["env_steps"]) for r in by_method["sb3_ppo"]] == [0, 2048, 4096]
    assert {r["regime"] for r in by_method["sb3_ppo"]} == {"none"} and {r["regime"] for r in by_method["sb3_ppo_bc"]} == {"some"}
    # The clone starts far above a random network on the same env.
    assert float(by_method["sb3_ppo_bc"][0]["normalized_return"]) > float(by_method["sb3_ppo"][0]["normalized_return"]) + 0.2
    saved = json.loads((cell_dir(out, load_spec(out), Cell("Hopper-v5", "sb3_ppo", "none", "none", 0, 0)) / "config.json").read_text())
    assert saved["settings"]["n_envs"] == 4 and saved["settings"]["net_arch"] == [256, 256]
    assert {s["method"] for s in csv_rows(out / "summary.csv")} == {"sb3_ppo", "sb3_ppo_bc"}
    again = run_bench(out, "--methods", "sb3_ppo,sb3_ppo_bc", "--regimes", "some", "--steps", "4096")
    assert again.exit_code == 0 and "0 to run" in again.output

