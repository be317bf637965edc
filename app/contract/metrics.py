"""The metric names the worker records in the database (``metric`` rows, per round or for
the whole experiment) and the dashboard and ``GET /api/v1/experiments/{id}/metrics`` read.

A run directory's ``metrics.csv`` (``trainer.loop.rundir.METRIC_FIELDS``) is the file
format of one run; where its column names differ from these, ``FROM_RUN_COLUMN`` maps them.
What each means for an operator: docs/operators.md.
"""

from __future__ import annotations

# A round's policy, on the true env (deterministic episodes).
TRUE_RETURN_MEAN = "true_return_mean"
TRUE_RETURN_STD = "true_return_std"
NORMALIZED_RETURN = "normalized_return"
ENV_STEPS = "env_steps"
# The experiment's references (no round).
BC_RETURN = "bc_return"
EXPERT_RETURN = "expert_return"
BEST_ROUND = "best_round"
# The reward fit on the labels of a round's clips (recorded at the labelled policy's round).
REWARD_VAL_ACC = "reward_val_acc"
REWARD_VAL_LOSS = "reward_val_loss"
REWARD_TRAIN_LOSS = "reward_train_loss"
RETURN_CORR = "return_corr"
LABELS_TOTAL = "labels_total"
USABLE_LABELS = "usable_labels"
# The live fit while labels arrive.
PREVIEW_LABELS = "preview_labels"
PREVIEW_VAL_ACC = "preview_val_acc"
# Where a round's time went: seconds_<stage> (bc, rollout, fit, ppo, evaluate, render, wait, ...).
SECONDS_PREFIX = "seconds_"

FROM_RUN_COLUMN = {"train_loss": REWARD_TRAIN_LOSS, "labels": LABELS_TOTAL}
"""metrics.csv column → metric name, where they differ."""


def seconds(stage: str) -> str:
    """The metric name of a stage's time: ``seconds_<stage>``."""
    return SECONDS_PREFIX + stage
