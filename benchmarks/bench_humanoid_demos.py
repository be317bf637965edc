"""Which Humanoid-v5 demos clone? BC's true return against the number of demo episodes and
the action noise they were collected with (issue 23, "Demos that clone").

For each noise level it collects whole episodes from the bundled expert with the
product's own command (``preflab demos collect --whole-episodes --action-noise X``: the
env runs the expert's action plus noise, the demos record the expert's own action, and
episodes that fall are left out), then clones a growing number of them with the
product's own loop, stopped after BC (``preflab run --env Humanoid-v5 --demos FILE --set
demo_episodes=N --until-round 0``: the Humanoid preset's BC, evaluated deterministically
on the loop's own evaluation episodes). The env's default demos (``demos.toml``, made at
first use) are one of these cells: 50 episodes at noise 0.1 from seed 1000. The rows of
the 10-episode file preflab shipped before (4 of its episodes fall) stay in ``bc.json``
as ``bundled``. Returns are normalised by the bundled expert's clean return (about 5,250)
and by each demo file's own mean return. A run directory is named by its demos and
``--set`` and reused when it exists, so a row may come from an earlier preset: each row
records the BC minibatch and updates it ran with.

    python benchmarks/bench_humanoid_demos.py --out benchmarks/results/humanoid-demos
    python benchmarks/bench_humanoid_demos.py --noise 0 0.1 --episodes 10 25 --seeds 0 1
    python benchmarks/bench_humanoid_demos.py --noise 0.1 --episodes 50 --seeds 0 1 2 --set bc_updates=3000
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loadgen import machine

ENV = "Humanoid-v5"


def preflab(*args: str) -> None:
    cmd = [sys.executable, "-m", "preflab.cli", *args]
    print("+", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def bc_return(run_dir: Path) -> tuple[float, float]:
    with (run_dir / "metrics.csv").open() as f:
        row0 = next(r for r in csv.DictReader(f) if r["round"] == "0")
    return float(row0["true_return_mean"]), float(row0["true_return_std"])


def demo_mean(path: Path) -> float:
    from trainer.types import Demos

    return float(Demos.load(path).episode_returns().mean())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1, 0.2])
    parser.add_argument("--episodes", type=int, nargs="+", default=[10, 25])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--collect-seed", type=int, default=1000, help="first episode seed of the collection")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a `preflab run` setting")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from trainer.experts import bundled_expert_dir

    expert = bundled_expert_dir(ENV)
    meta = json.loads((expert / "expert.json").read_text())
    clean = float(meta["eval"]["mean_return"])
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []

    settings = dict(kv.split("=", 1) for kv in args.set)
    suffix = "".join(f"-{k}{v}" for k, v in sorted(settings.items()))
    sets = [arg for k, v in sorted(settings.items()) for arg in ("--set", f"{k}={v}")]

    def clone(label: str, demos: Path, n: int | None, seed: int, noise: float | None) -> None:
        run_dir = args.out / "runs" / f"{label}-n{n or 'all'}{suffix}-seed{seed}"
        extra = ["--set", f"demo_episodes={n}"] if n else []
        if not (run_dir / "metrics.csv").exists():
            preflab("run", "--env", ENV, "--demos", str(demos), "--seed", str(seed), "--until-round", "0",
                    "--out", str(run_dir), *extra, *sets)  # fmt: skip
        mean, std = bc_return(run_dir)
        own = demo_mean(demos)
        ran = json.loads((run_dir / "config.json").read_text())  # the preset of the day, with --set
        settings_run = {k: ran[k] for k in ("bc_batch_size", "bc_updates")}
        rows.append({"demos": label, "noise": noise, "episodes": n, "seed": seed, "settings": settings, **settings_run,
                     "bc_return": mean, "bc_std": std, "demos_return": own, "bc_over_expert": mean / clean,
                     "bc_over_demos": mean / own})  # fmt: skip
        print(f"{label} n={n} {args.set} seed {seed}: BC {mean:.0f} ± {std:.0f} = {mean / clean:.3f} of the expert, "
              f"{mean / own:.3f} of its demos ({own:.0f})", flush=True)  # fmt: skip

    for noise in args.noise:
        path = args.out / f"demos-noise{noise:g}-{max(args.episodes)}.npz"
        if not path.exists():
            preflab("demos", "collect", "--expert", str(expert), "--out", str(path), "--episodes", str(max(args.episodes)),
                    "--seed", str(args.collect_seed), "--action-noise", str(noise), "--whole-episodes")  # fmt: skip
        for n in args.episodes:
            for seed in args.seeds:
                clone(f"noise{noise:g}", path, n, seed, noise)
    # Rows of earlier invocations stay, unless this one measured the same cell again.
    path = args.out / "bc.json"
    key = lambda r: (r["demos"], r["episodes"], r["seed"], tuple(sorted(r.get("settings", {}).items())))  # noqa: E731
    earlier = json.loads(path.read_text())["rows"] if path.exists() else []
    mine = {key(r) for r in rows}
    rows = [r for r in earlier if key(r) not in mine] + rows
    path.write_text(
        json.dumps({"machine": machine(), "env": ENV, "expert_clean_return": clean, "rows": rows}, indent=2)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
