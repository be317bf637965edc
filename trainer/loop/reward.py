"""Fitting the reward ensemble on the labels so far: the round's fit, and the live
preview fit (on copies) while a round's labels arrive."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.loop.labelled import LabelledData
from trainer.loop.sources import Answer
from trainer.types import Segment


def fit_reward(
    reward_model: Any,
    segments: Sequence[Segment],
    prefs: Sequence[tuple[int, int, float]],
    *,
    rng: np.random.Generator,
    val_mask: Sequence[bool] | None = None,
    weights: Sequence[float] | None = None,
    recent_segments: Sequence[Segment] | None = None,
    ensemble_size: int = 3,
    epochs: int | None = None,
    log_path: str | Path | None = None,
    round_index: int | None = None,
    seed: int = 0,
) -> tuple[Any, Any]:
    """Refit (or create and fit) the reward ensemble; renormalise on ``recent_segments``.

    Returns ``(reward_model, FitReport)``.
    """
    from trainer.reward_model import RewardModel, RewardModelConfig

    if reward_model is None:
        first = segments[0]
        reward_model = RewardModel(
            RewardModelConfig(
                obs_dim=first.obs.shape[1], act_dim=first.actions.shape[1], n_members=ensemble_size, env_id=first.env_id
            ),
            seed=seed,
        )
    report = reward_model.fit(
        segments,
        prefs,
        rng=rng,
        val_mask=val_mask,
        weights=weights,
        epochs=epochs,
        log_path=log_path,
        round_index=round_index,
    )
    reward_model.update_normalization(recent_segments if recent_segments else segments)
    return reward_model, report


def preview_fit(
    config: LearningSettings,
    segments_dir: Path,
    r: int,
    answers: Sequence[Answer],
    reward_model: Any,
    data: LabelledData,
    rng: np.random.Generator,
    round_segs: list[Segment],
    labeller_weights: dict[int, float] | None = None,
) -> Any:
    """A quick version of the fit round ``r`` will make with ``answers`` (a quarter of
    its epochs, from the same start), on copies: the run's labels, generator, reward
    model and torch's random state are left as they were, so the round's own fit
    (when its labels are in) is the one it always was."""
    import copy

    import torch

    cfg = config
    trial = data.copy()
    trial_rng = copy.deepcopy(rng)
    with torch.random.fork_rng(devices=[]):
        trial.add_answers(r, answers, trial_rng, cfg.val_fraction, segments_dir)
        if not trial.prefs:
            return None
        val = trial.val_mask if any(trial.val_mask) and not all(trial.val_mask) else None
        _, fit = fit_reward(
            copy.deepcopy(reward_model),
            trial.segments,
            trial.prefs,
            rng=trial_rng,
            val_mask=val,
            weights=trial.weights(labeller_weights or {}),
            recent_segments=round_segs,
            ensemble_size=cfg.ensemble_size,
            epochs=max(1, cfg.reward_epochs // 4),
            round_index=r,
            seed=cfg.seed,
        )
    return fit
