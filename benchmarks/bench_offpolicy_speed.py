"""Env steps per second of SB3's SAC and TD3 on Humanoid-v5 on one core, by batch size and
net width: what sets the Humanoid expert's wall time (docs/trainer.md, "The bundled
Humanoid expert"). Pin it to a free core for numbers worth comparing:

    MUJOCO_GL=egl taskset -c 1 .venv/bin/python benchmarks/bench_offpolicy_speed.py

Each setting warms up (random actions, then updates start), then times ``--steps`` steps
with one gradient step each (train_freq 1, gradient_steps 1). Side by side in one run, so
the ratios are what to read.
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Humanoid-v5")
    parser.add_argument("--steps", type=int, default=300, help="timed steps per setting")
    args = parser.parse_args()

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC, TD3

    torch.set_num_threads(1)
    env = gym.make(args.env)
    settings = [("sac", 256, 256), ("sac", 128, 256), ("sac", 64, 256), ("td3", 256, 256), ("td3", 128, 256), ("sac", 256, 128)]
    base = None
    print(f"{'algo':<5} {'batch':>5} {'net':>5} {'steps/s':>8} {'÷ SAC 256':>9}")
    for algo, batch, width in settings:
        cls = SAC if algo == "sac" else TD3
        model = cls("MlpPolicy", env, batch_size=batch, learning_starts=300, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": [width, width]})  # fmt: skip
        model.learn(400)
        t = time.perf_counter()
        model.learn(args.steps, reset_num_timesteps=False)
        rate = args.steps / (time.perf_counter() - t)
        base = base or rate
        print(f"{algo:<5} {batch:>5} {width:>5} {rate:>8.1f} {rate / base:>9.2f}", flush=True)


if __name__ == "__main__":
    main()
