"""The database events: each finished round's metrics and round rows for the dashboard
(the fit's at the labelled policy's round, the new policy's at its own), and at the end
the policy the experiment ships and why (``best_policy.json``)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.contract import metrics as M
from app.contract.layout import BEST_POLICY_FILE, PICK_METHOD
from app.contract.settings import LearningSettings
from trainer.loop.events import RunEvents
from trainer.loop.rundir import SELECTION_FILE
from trainer.worker.paths import ExperimentFiles, atomic_write_json
from trainer.worker.progress import Progress
from trainer.worker.publish import ClipPublisher


class DatabaseEvents(RunEvents):
    """Mirrors a run's rounds to ``metric`` and ``round`` rows; ``after_round`` is asked,
    once a round is mirrored, whether the worker stops there (it raises if so)."""

    def __init__(
        self,
        experiment_id: int,
        env_id: str,
        config: LearningSettings,
        files: ExperimentFiles,
        clips: ClipPublisher,
        progress: Progress,
        after_round: Callable[[int], None],
    ) -> None:
        self.experiment_id = experiment_id
        self.env_id = env_id
        self.config = config
        self.files = files
        self.clips = clips
        self.progress = progress
        self.after_round = after_round
        self.finished_run = False  # whether the run ended with every round done

    def round_done(self, r: int, row: dict[str, Any], state: dict[str, Any]) -> None:
        """Mirror round r's metrics to the database for the dashboard: the fit's at the
        labelled policy's round (r − 1), the new policy's true return at r."""
        if r == 0:
            values = {M.EXPERT_RETURN: state.get("expert_return")}
            if self.config.method != "pref_only":
                values[M.BC_RETURN] = row["true_return_mean"]
            self.progress.put_metrics(None, values)
        else:
            columns = ("reward_val_acc", "reward_val_loss", "train_loss", "return_corr", "labels", "usable_labels")
            fit = {M.FROM_RUN_COLUMN.get(c, c): row.get(c) for c in columns}
            self.progress.put_metrics(r - 1, {k: _number(v) for k, v in fit.items()})
            self.clips.round_row(r - 1, status="done")
        self.clips.round_row(r, checkpoint=self.files.policy_dir(r))
        # Where the round's time went (trainer.run: bc, rollout, fit, ppo, evaluate), beside
        # the worker's own stages (render, database, query_selection, reward_preview, wait).
        self.progress.put_metrics(r, {k: float(v) for k, v in row.items() if k.startswith(M.SECONDS_PREFIX)})
        self.progress.put_metrics(
            r,
            {
                M.TRUE_RETURN_MEAN: row["true_return_mean"],
                M.TRUE_RETURN_STD: row["true_return_std"],
                M.ENV_STEPS: float(row["env_steps"]),
                M.NORMALIZED_RETURN: _number(row.get("normalized_return")),
            },
        )
        self.progress.set_phase(f"round {r} of {self.config.rounds} done: true return {row['true_return_mean']:.0f}")
        self.after_round(r)

    def finished(self, out: Path, state: dict[str, Any]) -> None:
        """Say which policy the experiment ships and why (``best_policy.json``)."""
        path = out / SELECTION_FILE
        if not path.exists():  # bc_only / true_reward: the last policy
            shipped, why = int(state["completed_round"]), "the last round's (no learned reward to choose by)"
            pick: dict[str, Any] = {"round": shipped, "method": "last round"}
        else:
            selection = json.loads(path.read_text())
            chosen = selection.get("ppo_reward_pick") or selection
            shipped = int(chosen["round"])
            why = "the one the learned reward prefers over whole deterministic episodes"
            pick = {
                "round": shipped,
                "scores": chosen.get("scores"),
                "reward_model_round": selection.get("reward_model_round"),
                "method": PICK_METHOD,
                "true_return_mean": chosen.get("true_return_mean"),
                "normalized_return": chosen.get("normalized_return"),
            }
        atomic_write_json(out / BEST_POLICY_FILE, {**pick, "experiment_id": self.experiment_id, "env_id": self.env_id})
        self.progress.put_metrics(None, {M.BEST_ROUND: float(shipped)})
        self.finished_run = True
        self.progress.set_phase(
            f"finished: {self.config.rounds} rounds, {self.config.labels} labels; ships round {shipped}'s policy, {why}"
        )


def _number(value: Any) -> float | None:
    """A metrics-row value as a float (None where empty)."""
    if value is None or value == "":
        return None
    return float(value)
