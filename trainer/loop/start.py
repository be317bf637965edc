"""What a run starts from: its demos (all of them, and the part BC trains on), the
reference returns its rounds are normalised by, and round 0's policy (BC from the demos,
or a random policy for ``pref_only``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.loop.evaluation import EVAL_SEED
from trainer.timing import timed
from trainer.types import Demos, check_env_dims


def load_demos(config: LearningSettings) -> tuple[Demos, Demos, float | None]:
    """(all demos, the part BC trains on, expert return) for a run's settings."""
    from trainer.demos import bundled_demos_path, slice_demos

    path = Path(config.demos) if config.demos else bundled_demos_path(config.env_id)
    demos = Demos.load(path)
    check_env_dims(demos.obs, demos.actions, config.env_id, str(path))
    expert = demos.meta.get("expert_return")
    if isinstance(expert, dict):  # trainer.demos.collect_demos stores {"mean", "std"}
        expert = expert.get("mean")
    if expert is None and not np.isnan(demos.rewards).any():
        expert = float(np.mean(demos.episode_returns()))
    bc_demos = demos
    if config.demo_episodes > 0:
        if config.demo_episodes > demos.n_episodes:
            raise ValueError(f"--demo-episodes {config.demo_episodes}: {path} holds only {demos.n_episodes} episodes")
        rng = np.random.default_rng([config.seed, 7])
        bc_demos = demos.take_episodes(np.sort(rng.choice(demos.n_episodes, config.demo_episodes, replace=False)))
    if config.n_demo_segments > 0:
        bc_demos = slice_demos(bc_demos, config.n_demo_segments, config.demo_segment_len, seed=config.seed)
    return demos, bc_demos, (float(expert) if expert is not None else None)


def reference_returns(config: LearningSettings) -> tuple[float | None, float]:
    """The expert's return (1.0) and a random policy's (0.0) for ``config``'s env."""
    from trainer.rollout import random_policy_return

    _, _, expert = load_demos(config)
    rand, _ = random_policy_return(config.env_id, config.eval_episodes, seed=EVAL_SEED)
    return expert, rand


def starting_policy(
    config: LearningSettings,
    checkpoint: Path,
    bc_demos_path: Path,
    ppo_config: Any,
    seconds: dict[str, float],
    log: Callable[[str], None],
) -> tuple[Any, Demos | None]:
    """Round 0's policy, saved to ``checkpoint``, and the demos BC trained on (saved to
    ``bc_demos_path``; None for ``pref_only``, whose policy is random). BC's wall time
    goes to ``seconds["bc"]``."""
    from trainer.bc import BCConfig, clone
    from trainer.ppo import new_bundle

    cfg = config
    if cfg.method == "pref_only":
        bundle = new_bundle(cfg.env_id, seed=cfg.seed, config=ppo_config)
        bundle.save(checkpoint)
        return bundle, None
    _, bc_demos, _ = load_demos(cfg)
    log(f"BC on {len(bc_demos.obs)} demo transitions ({bc_demos.n_episodes} windows)")
    with timed(seconds, "bc"):
        bundle, report = clone(
            bc_demos,
            cfg.env_id,
            checkpoint,
            seed=cfg.seed,
            config=BCConfig(
                n_updates=cfg.bc_updates,
                batch_size=cfg.bc_batch_size,
                log_std_scaled=cfg.bc_std_scaled,
                val_episode_fraction=cfg.bc_val_episodes,
                patience=cfg.bc_patience if cfg.bc_val_episodes > 0 else 0,
            ),
            ppo_config=ppo_config,
        )
        bc_demos.save(bc_demos_path)
        kept = ""
        if report.best:
            kept = (
                f", kept update {int(report.best['updates'])} of {report.rows[-1]['updates']:.0f} "
                f"(validation loss {report.best['val_loss']:.4g}, {report.n_val} held-out transitions)"
            )
        log(f"BC done: train loss {report.train_loss:.4g} in {report.seconds:.1f}s{kept}")
    return bundle, bc_demos
