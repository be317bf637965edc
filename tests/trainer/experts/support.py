"""Helpers for the expert tests: tiny settings that train in seconds, a terse way to start
a run, and readers for what a run leaves on disk."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_pkl

from trainer.experts import ExpertConfig, ExpertResult, train_expert

ENV = "Hopper-v5"
# Small enough to train in a few seconds; big enough to exercise rollouts, updates, checkpoints.
TINY_PPO = {"n_steps": 256, "batch_size": 128, "n_epochs": 1, "policy_kwargs": {"net_arch": [16, 16]}}
LEARNING_STARTS = 100
# Tiny nets and buffer: a few hundred steps take a second or two.
TINY_SAC = {"learning_starts": LEARNING_STARTS, "batch_size": 64, "buffer_size": 20_000, "policy_kwargs": {"net_arch": [32, 32]}}
TINY_PARAMS = [f"{k}={json.dumps(v)}" for k, v in TINY_SAC.items()]


def train(env_id: str, out_dir: Path | str, total_timesteps: int, *, log: Any = print, command: str | None = None,
          **settings: Any) -> ExpertResult:  # fmt: skip
    """``train_expert`` on an ``ExpertConfig`` of these settings."""
    config = ExpertConfig(env_id=env_id, out_dir=out_dir, total_timesteps=total_timesteps, **settings)
    return train_expert(config, log=log, command=command)


def flat(output: str) -> str:
    """CLI output without rich's box drawing and line wrapping, for substring checks."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", output)


def buffer_size(path: Path) -> int:
    return load_from_pkl(path).size()


def train_log(out: Path) -> list[dict[str, str]]:
    with (out / "train_log.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def saved_model(path: Path) -> SAC:
    return SAC.load(str(path), device="cpu", buffer_size=1)
