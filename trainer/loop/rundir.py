"""A run directory's files: ``config.json`` (and how two configs are compared on
resume), ``state.json`` (the last complete round, written last), and the per-round CSVs
(``metrics.csv``, ``labels.csv``, ``reward_fit.csv``,
``ppo_stats.csv``), whose rows of an unfinished round are dropped when it reruns."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.contract.choices import SLIGHT_TARGET
from app.contract.settings import RETIRED, LearningSettings
from trainer.files import atomic_write_bytes
from trainer.loop.labelled import LabelledData

METRIC_FIELDS = [
    "round",
    "method",
    "env_steps",
    "labels",
    "usable_labels",
    "true_return_mean",
    "true_return_std",
    "normalized_return",
    "reward_val_acc",
    "reward_val_loss",
    "train_loss",
    "return_corr",
    "segment_true_return_mean",
    "wall_time_s",
]
STATE_FILE = "state.json"
PPO_STATS_FILE = "ppo_stats.csv"
PPO_STAT_FIELDS = [
    "round",
    "env_steps",
    "approx_kl",
    "clip_fraction",
    "std",
    "explained_variance",
    "value_loss",
    "learning_rate",
    "bc_weight",
    "bc_loss",
]
LABEL_FIELDS = [
    "round", "left", "right", "choice", "target", "is_val", "left_true_return", "right_true_return", "labeller_id",
    "strength",
]  # fmt: skip
SELECTION_FILE = "selection.json"
# Settings added after results were recorded, with the value that reproduces the runs
# made before them: a config holding that value is the same run as one without the key
# (so old run directories resume and old grid cells stay valid).
LATER_SETTINGS: dict[str, Any] = {
    "ppo_lr_anneal": False,
    "ppo_target_kl": 0.0,
    "bc_floor": 0.0,
    "fallen_learned_reward": None,
    "skip_fallen_windows": False,
    "bc_std_scaled": False,
    "ppo_n_epochs": 10,
    "ppo_gamma": 0.99,
    "ppo_gae_lambda": 0.95,
    "ppo_batch_size": 64,
    "true_reward_bc_term": False,
    "first_round_labels": 0.0,
    "training_horizon": 0,
    "first_round_min_labels": 0,
    "bc_batch_size": 10_000,
    "segment_seconds": 1.5,
    "reliability_weights": True,
    "drop_flagged_labellers": True,
    "slight_preference_target": 0.75,
    "bc_val_episodes": 0.0,
    "bc_patience": 200,
    # Settings since retired (app.contract.settings.RETIRED), at the value that meant "off":
    # configs saved while they existed compare as before.
    **RETIRED,
}
# Settings that decide how clips are shown and labels gathered, not what is learned: a run
# resumes with them changed (an operator may lengthen a timeout mid-run).
HANDLING_SETTINGS = frozenset(
    name
    for name, f in LearningSettings.model_fields.items()
    if isinstance(f.json_schema_extra, dict) and f.json_schema_extra.get("group") == "labelling"
)


def config_identity(config: dict[str, Any]) -> dict[str, Any]:
    """A run config as compared on resume: later settings at their neutral value dropped."""
    return {
        k: v
        for k, v in config.items()
        if k not in HANDLING_SETTINGS and not (k in LATER_SETTINGS and v == LATER_SETTINGS[k])
    }


def append_csv(path: Path, fields: Sequence[str], rows: Sequence[dict[str, Any]]) -> None:
    """Append ``rows`` to a CSV, writing the header first when the file is new; missing
    keys are written empty. A file begun by an older version keeps its own columns (a
    field it lacks is not written), so its rows stay readable."""
    new = not path.exists() or path.stat().st_size == 0
    if not new:
        with path.open(newline="") as f:
            header: list[str] = next(csv.reader(f), [])
        fields = header or list(fields)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        if new:
            w.writeheader()
        w.writerows({k: row.get(k, "") for k in fields} for row in rows)


class RunFiles:
    """The files of the run directory ``out``; ``segments/`` holds the labelled segments,
    ``checkpoints/round_NNN`` each round's policy and reward model."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.segments_dir = self.out / "segments"
        self.ckpt_dir = self.out / "checkpoints"

    def write_config(self, config: dict[str, Any]) -> None:
        atomic_write_bytes(self.out / "config.json", json.dumps(config, indent=2).encode())

    def check_resume(self, config: dict[str, Any]) -> dict[str, Any] | None:
        """The state to resume from (None: a new run); refuses a directory of another run."""
        state_path = self.out / STATE_FILE
        if not state_path.exists():
            if (self.out / "metrics.csv").exists():
                raise RuntimeError(f"{self.out} holds metrics but no {STATE_FILE}; pass a new --out")
            return None
        state = json.loads(state_path.read_text())
        if "completed_round" not in state:
            raise RuntimeError(
                f"{self.out} holds a run of an earlier preflab version (its {STATE_FILE} has no completed "
                "round); start a new experiment (or pass a new --out) to train with this one"
            )
        saved = config_identity(json.loads((self.out / "config.json").read_text()))
        current = config_identity(json.loads(json.dumps(config)))
        if saved != current:
            diff = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
            raise RuntimeError(
                f"{self.out} holds a run with other settings (differs in: {', '.join(diff)}); "
                "rerun with the same settings to resume it, or pass a new --out"
            )
        return state

    def drop_rows_after(self, completed_round: int) -> None:
        """Forget metrics/labels a round wrote before it was interrupted (it reruns)."""
        for name in ("metrics.csv", "labels.csv", "reward_fit.csv", PPO_STATS_FILE):
            path = self.out / name
            if not path.exists():
                continue
            with path.open() as f:
                rows = list(csv.reader(f))
            if not rows:
                continue
            col = rows[0].index("round")
            kept = [rows[0]] + [row for row in rows[1:] if int(row[col]) <= completed_round]
            if len(kept) != len(rows):
                with path.open("w", newline="") as f:
                    csv.writer(f).writerows(kept)

    def write_state(self, state: dict[str, Any]) -> None:
        atomic_write_bytes(self.out / STATE_FILE, json.dumps(state, indent=2).encode())

    def append_metrics(self, row: dict[str, Any]) -> None:
        append_csv(self.out / "metrics.csv", METRIC_FIELDS, [row])

    def append_ppo_stats(self, r: int, bundle: Any) -> None:
        """The last PPO update's statistics of round ``r`` (SB3's logger keeps them until
        its next dump): how far updates move the policy, and what it has become."""
        logged = dict(bundle.model.logger.name_to_value)
        row = {"round": r, "env_steps": int(bundle.model.num_timesteps)}
        row.update({key: logged.get(f"train/{key}", "") for key in PPO_STAT_FIELDS[2:]})
        append_csv(self.out / PPO_STATS_FILE, PPO_STAT_FIELDS, [row])

    def append_labels(self, rows: list[dict[str, Any]]) -> None:
        append_csv(self.out / "labels.csv", LABEL_FIELDS, rows)

    def load_labelled(self, slight_target: float = SLIGHT_TARGET) -> LabelledData:
        """Labelled segments and preferences saved by finished rounds; later labels of
        "slightly better" teach ``slight_target``."""
        data = LabelledData(slight_target=slight_target)
        path = self.out / "labels.csv"
        if path.exists():
            with path.open() as f:
                for row in csv.DictReader(f):
                    data.add_row(row, self.segments_dir)
        return data
