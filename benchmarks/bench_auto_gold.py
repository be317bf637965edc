"""How often is the worker's own gold answer (trainer/worker/gold.py) the true return's?

The worker marks gold, with the upright clip as the answer, pairs of one round's clips
where one clip keeps the agent up and the other falls in its first half. This rolls the
kind of clips a round shows (one policy's sampled actions, cut as the worker cuts them,
``skip_fallen`` on) and counts, over every such pair, how often the upright clip also has
the higher true return (the training env's reward, the one the B-Pref teachers judge
by). Pairs where the fall comes anywhere in the clip are counted beside them, to show what
the first-half condition buys.

Policies: the bundled expert with Gaussian noise added to its actions at a few scales of
the action half range (0: the expert's own sampled gait; larger: a weaker agent that
falls more, as the clone and the early PPO rounds do).

    python benchmarks/bench_auto_gold.py                          # Hopper-v5, 4 noise levels
    python benchmarks/bench_auto_gold.py --segments 200 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loadgen import machine


def pairs_agreement(segments: list, early_only: bool) -> dict:
    from trainer.worker.gold import falls_early, upright

    ups = [s for s in segments if upright(s)]
    downs = [s for s in segments if (falls_early(s) if early_only else not upright(s))]
    agree = [float(u.true_return > d.true_return) for u in ups for d in downs]
    margin = [u.true_return - d.true_return for u in ups for d in downs]
    return {
        "pairs": len(agree),
        "agreement": float(np.mean(agree)) if agree else None,
        "worst_margin": float(np.min(margin)) if margin else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.3, 0.6, 1.0])
    parser.add_argument("--segments", type=int, default=120, help="clips rolled per policy (a round's pool)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from trainer.experts.loading import bundled_expert_dir, load_expert
    from trainer.rollout import as_policy_fn, collect_segments
    from trainer.worker.gold import falls_early, upright

    model, vecnorm = load_expert(bundled_expert_dir(args.env))
    expert = as_policy_fn(model, vecnorm, deterministic=True)
    half = (model.action_space.high - model.action_space.low) / 2
    rows = []
    for noise in args.noise:
        for seed in args.seeds:
            rng = np.random.default_rng([seed, 31])

            def act(obs: np.ndarray, noise: float = noise, rng: np.random.Generator = rng) -> np.ndarray:
                a = expert(obs)
                return a + noise * half * rng.standard_normal(a.shape)

            segs = collect_segments(act, args.env, args.segments, seed=seed, skip_fallen=True)
            row = {
                "noise": noise,
                "seed": seed,
                "clips": len(segs),
                "upright": sum(upright(s) for s in segs),
                "falls_early": sum(falls_early(s) for s in segs),
                "falls_late": sum(not upright(s) and not falls_early(s) for s in segs),
                "rule": pairs_agreement(segs, early_only=True),
                "any_fall": pairs_agreement(segs, early_only=False),
            }
            rows.append(row)
            r, a = row["rule"], row["any_fall"]
            print(
                f"noise {noise:.1f} seed {seed}: {row['upright']} up, {row['falls_early']} fall early, "
                f"{row['falls_late']} late | rule: {r['pairs']} pairs, agree {r['agreement']} | "
                f"any fall: {a['pairs']} pairs, agree {a['agreement']}",
                flush=True,
            )
    for key in ("rule", "any_fall"):
        n = sum(r[key]["pairs"] for r in rows)
        hit = sum(r[key]["pairs"] * (r[key]["agreement"] or 0.0) for r in rows)
        print(f"{key}: {n} pairs, upright clip has the higher true return in {hit / n if n else float('nan'):.4f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "env": args.env, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
