"""A round's PPO: its settings from the run's, ``steps`` more PPO steps on the learned
(or true) reward, and the learning rate annealed over the whole run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.contract.settings import LearningSettings
from trainer.types import Demos


def ppo_round(
    bundle: Any,
    reward_model: Any,
    env_id: str,
    steps: int,
    *,
    seed: int,
    value_warmup_timesteps: int,
    bc_demos: Demos | None = None,
    bc_coef: float = 0.0,
    bc_decay_timesteps: int = 1,
    bc_floor: float = 0.0,
    out_dir: str | Path | None = None,
) -> Any:
    """``steps`` more PPO steps of ``bundle`` on ``reward_model`` (None: the true reward)."""
    from trainer.ppo import finetune

    return finetune(
        bundle,
        reward_model,
        env_id,
        steps,
        seed=seed,
        value_warmup_timesteps=value_warmup_timesteps,
        bc_obs=None if bc_demos is None else bc_demos.obs,
        bc_actions=None if bc_demos is None else bc_demos.actions,
        bc_coef=bc_coef if bc_demos is not None else 0.0,
        bc_decay_timesteps=bc_decay_timesteps,
        bc_floor=bc_floor,
        out_dir=out_dir,
    )


def anneal_learning_rate(model: Any, lr: float, total_steps: int) -> None:
    """Make ``model``'s learning rate fall linearly from ``lr`` to 0 at ``total_steps``.

    SB3 computes a schedule's progress per ``learn`` call; the run calls ``learn`` once
    per round, so the schedule reads the model's own step counter instead."""
    total = max(1, int(total_steps))
    model.lr_schedule = lambda _progress: lr * max(0.0, 1.0 - model.num_timesteps / total)


def ppo_config(config: LearningSettings) -> Any:
    """The ``PPOConfig`` a run's policies are made and loaded with."""
    from trainer.envs import TRAINING_HORIZON
    from trainer.ppo import PPOConfig

    cfg = config
    n_steps = cfg.ppo_n_steps or max(64, 2048 // cfg.n_envs)
    return PPOConfig(
        horizon=cfg.training_horizon or TRAINING_HORIZON,
        n_envs=cfg.n_envs,
        n_steps=n_steps,
        learning_rate=cfg.ppo_lr,
        n_epochs=cfg.ppo_n_epochs,
        gamma=cfg.ppo_gamma,
        gae_lambda=cfg.ppo_gae_lambda,
        batch_size=cfg.ppo_batch_size,
        target_kl=cfg.ppo_target_kl or None,
        fallen_reward=cfg.fallen_learned_reward,
    )
