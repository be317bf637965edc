"""What the learning loop's tests share: a tiny run's settings (for ``preflab run`` and
as ``LearningSettings``), reading its CSVs, and interrupting it."""

import csv

from app.contract.settings import LearningSettings as RunConfig

TINY = [
    "--labels", "16", "--steps", "2048", "--rounds", "2", "--set", "n_envs=2", "--set", "ppo_n_steps=256",
    "--set", "value_warmup_timesteps=512", "--set", "reward_epochs=5", "--set", "bc_updates=50",
    "--set", "eval_episodes=2", "--set", "segments_per_round=12", "--set", "n_demo_segments=5",
]


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def _config(demos_file, **kw):
    base = dict(
        env_id="Hopper-v5", demos=str(demos_file), labels=16, steps=2048, rounds=2, n_envs=2, ppo_n_steps=256,
        value_warmup_timesteps=512, reward_epochs=5, bc_updates=50, eval_episodes=2, segments_per_round=12,
    )
    base.update(kw)
    return RunConfig(**base)


def stop_in_round_2(line: str) -> None:
    """A run's log callback that interrupts it as round 2 starts (round 1 is complete)."""
    if line.startswith("round 2:"):
        raise KeyboardInterrupt
