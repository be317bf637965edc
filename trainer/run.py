"""The learning loop, written once: BC → (segments → pairs → labels → reward fit → PPO →
evaluation) per round, then the pick of the policy to ship. ``preflab run`` and the
benchmark grid run it with an in-process teacher (``TeacherLabels``); the worker runs it
with the database as its label source (``trainer.worker``). What differs is passed in:
the ``LabelSource`` and the ``RunEvents``; the settings are ``LearningSettings``.

Round 0 is the starting policy (BC, or a random one for ``pref_only``) evaluated before
any preference; round r ≥ 1 labels segments of the policy left by round r−1, refits the
reward and runs ``steps / rounds`` PPO steps. Everything a round produced is saved under
``OUT`` before the next starts, so an interrupted run continues from its last complete
round when started again with the same settings.

Methods (the paper's comparison):

- ``bc_pref``: BC initialisation + preference learning (the product).
- ``pref_only``: preference learning from a random policy (Christiano et al.).
- ``bc_only``: the BC policy alone, evaluated once.
- ``true_reward``: BC initialisation + PPO on the env's true reward (upper bound).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.files import atomic_write_bytes
from trainer.labels import CHOICES, USABLE_CHOICES, preference_target
from trainer.types import Demos, Segment, check_env_dims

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
SELECTION_FILE = "selection.json"
# Roll-outs that pick a run's policy by the learned reward use their own episode seeds.
SELECT_SEED = 20_000
# Settings added after results were recorded, with the value that reproduces the runs
# made before them: a config holding that value is the same run as one without the key
# (so old run directories resume and old grid cells stay valid).
LATER_SETTINGS: dict[str, Any] = {
    "demo_prefs": 0,
    "ppo_lr_anneal": False,
    "rollback": False,
    "norm_random_steps": 0,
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
    "reward_disagreement": 0.0,
    "first_round_labels": 0.0,
    "training_horizon": 0,
    "first_round_min_labels": 0,
    "bc_batch_size": 10_000,
    "segment_seconds": 1.5,
}
# Settings that decide how clips are shown and labels gathered, not what is learned: a run
# resumes with them changed (an operator may lengthen a timeout mid-run).
HANDLING_SETTINGS = frozenset(
    name for name, f in LearningSettings.model_fields.items() if (f.json_schema_extra or {}).get("group") == "labelling"
)


def config_identity(config: dict[str, Any]) -> dict[str, Any]:
    """A run config as compared on resume: later settings at their neutral value dropped."""
    return {
        k: v
        for k, v in config.items()
        if k not in HANDLING_SETTINGS and not (k in LATER_SETTINGS and v == LATER_SETTINGS[k])
    }


# Every evaluation uses the same episode seeds, so rounds differ only by the policy.
EVAL_SEED = 10_000


# --------------------------------------------------------------------------- pieces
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


def make_round_segments(
    bundle: Any,
    env_id: str,
    n_segments: int,
    *,
    seed: int,
    round_index: int,
    checkpoint: str | None = None,
    skip_fallen: bool = False,
    seconds: float | None = None,
) -> list[Segment]:
    """Roll the bundle's current policy (sampled actions) and cut 1.5 s segments
    (``skip_fallen``: none that starts after a fall; ``trainer.rollout.collect_segments``)."""
    from trainer.envs import segment_steps
    from trainer.rollout import collect_segments

    return collect_segments(
        bundle.model,
        env_id,
        n_segments,
        seed=seed,
        obs_normalizer=bundle.vecnorm,
        deterministic=False,
        seg_len=segment_steps(env_id, seconds) if seconds is not None else None,
        horizon=bundle.config.horizon,
        meta={"round": round_index, "checkpoint": checkpoint},
        skip_fallen=skip_fallen,
    )


def choose_pairs(
    reward_model: Any,
    segments: Sequence[Segment],
    n_pairs: int,
    *,
    rng: np.random.Generator,
    strategy: str = "disagreement",
    candidates_factor: int = 10,
    exclude: set[tuple[int, int]] | None = None,
) -> list[tuple[int, int]]:
    """Pairs (indices into ``segments``) to label: most-disagreed, or uniform without a model."""
    from trainer.reward_model import select_pairs

    return select_pairs(
        reward_model, segments, n_pairs, rng=rng, candidates_factor=candidates_factor, strategy=strategy,
        exclude=exclude or None,
    )  # fmt: skip


def label_pairs(
    teacher: Any, segments: Sequence[Segment], pairs: Sequence[tuple[int, int]], rng: np.random.Generator
) -> list[str]:
    """The teacher's choice for each pair, the first segment shown on the left."""
    return [teacher.label(segments[i].true_rewards, segments[j].true_rewards, rng) for i, j in pairs]


def fit_reward(
    reward_model: Any,
    segments: Sequence[Segment],
    prefs: Sequence[tuple[int, int, float]],
    *,
    rng: np.random.Generator,
    val_mask: Sequence[bool] | None = None,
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
        segments, prefs, rng=rng, val_mask=val_mask, epochs=epochs, log_path=log_path, round_index=round_index
    )
    reward_model.update_normalization(recent_segments if recent_segments else segments)
    return reward_model, report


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


def append_csv(path: Path, fields: Sequence[str], rows: Sequence[dict[str, Any]]) -> None:
    """Append ``rows`` to a CSV, writing the header first when the file is new; missing
    keys are written empty."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        if new:
            w.writeheader()
        w.writerows({k: row.get(k, "") for k in fields} for row in rows)


def normalized_return(mean: float, expert: float | None, random: float | None) -> float | str:
    """(R − R_random) / (R_expert − R_random): 0 is a random policy, 1 the demonstrator.
    Empty when the expert's return is unknown."""
    if expert is None:
        return ""
    base = random or 0.0
    return (mean - base) / (expert - base) if expert != base else ""


def reference_returns(config: LearningSettings) -> tuple[float | None, float]:
    """The expert's return (1.0) and a random policy's (0.0) for ``config``'s env."""
    from trainer.rollout import random_policy_return

    _, _, expert = load_demos(config)
    rand, _ = random_policy_return(config.env_id, config.eval_episodes, seed=EVAL_SEED)
    return expert, rand


def evaluate_bundle(bundle: Any, env_id: str, n_episodes: int, seed: int) -> tuple[float, float]:
    """True return (mean, std) of the bundle's deterministic policy on the true env."""
    from trainer.rollout import evaluate

    return evaluate(bundle.model, env_id, n_episodes, seed, obs_normalizer=bundle.vecnorm, deterministic=True)


def segments_per_round(config: LearningSettings, pairs_per_round: int) -> int:
    """Enough segments that 10× candidate pairs exist, and at least 20."""
    if config.segments_per_round > 0:
        return config.segments_per_round
    need = math.ceil((1 + math.sqrt(1 + 8 * config.candidates_factor * pairs_per_round)) / 2) + 1
    return max(20, need)


# --------------------------------------------------------------------------- the loop
class Run:
    """One run directory: config, metrics.csv, labels, checkpoints; resumable by round.

    ``labels`` is where a round's labels come from (default: the in-process teacher the
    settings name, ``TeacherLabels``; the worker passes the database's). ``events`` hears
    of every finished round and of the run's end (the worker mirrors them to the
    database); both leave the algorithm alone."""

    def __init__(
        self,
        config: LearningSettings,
        out: str | Path,
        log: Callable[[str], None] = print,
        *,
        labels: LabelSource | None = None,
        events: RunEvents | None = None,
    ) -> None:
        self.config = config
        self.out = Path(out)
        self.log = log
        self.segments_dir = self.out / "segments"
        self.ckpt_dir = self.out / "checkpoints"
        self.labels = labels if labels is not None else TeacherLabels(config)
        self.events = events if events is not None else RunEvents()

    # -- persistence
    def _config_dict(self) -> dict[str, Any]:
        return self.config.dump()

    def _check_resume(self) -> dict[str, Any] | None:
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
        current = config_identity(json.loads(json.dumps(self._config_dict())))
        if saved != current:
            diff = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
            raise RuntimeError(
                f"{self.out} holds a run with other settings (differs in: {', '.join(diff)}); "
                "rerun with the same settings to resume it, or pass a new --out"
            )
        return state

    def _drop_rows_after(self, completed_round: int) -> None:
        """Forget metrics/labels a round wrote before it was interrupted (it reruns)."""
        for name in ("metrics.csv", "labels.csv", "auto_labels.csv", "reward_fit.csv", PPO_STATS_FILE):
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

    def _write_state(self, state: dict[str, Any]) -> None:
        atomic_write_bytes(self.out / STATE_FILE, json.dumps(state, indent=2).encode())

    def _append_metrics(self, row: dict[str, Any]) -> None:
        append_csv(self.out / "metrics.csv", METRIC_FIELDS, [row])

    def _append_ppo_stats(self, r: int, bundle: Any) -> None:
        """The last PPO update's statistics of round ``r`` (SB3's logger keeps them until
        its next dump): how far updates move the policy, and what it has become."""
        logged = dict(bundle.model.logger.name_to_value)
        row = {"round": r, "env_steps": int(bundle.model.num_timesteps)}
        row.update({key: logged.get(f"train/{key}", "") for key in PPO_STAT_FIELDS[2:]})
        append_csv(self.out / PPO_STATS_FILE, PPO_STAT_FIELDS, [row])

    def _append_labels(self, rows: list[dict[str, Any]], name: str = "labels.csv") -> None:
        fields = ["round", "left", "right", "choice", "target", "is_val", "left_true_return", "right_true_return"]
        append_csv(self.out / name, fields, rows)

    def _load_labelled(self) -> LabelledData:
        """Labelled segments and preferences saved by finished rounds."""
        data = LabelledData()
        for name, counted in (("labels.csv", True), ("auto_labels.csv", False)):
            path = self.out / name
            if path.exists():
                with path.open() as f:
                    for row in csv.DictReader(f):
                        data.add_row(row, self.segments_dir, counted=counted)
        return data

    # -- the run
    def run(self) -> Path:
        """Run (or resume) every round; returns the path of metrics.csv."""
        import torch

        torch.set_num_threads(1)
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        state = self._check_resume()
        atomic_write_bytes(self.out / "config.json", json.dumps(self._config_dict(), indent=2).encode())
        bundle, reward_model, bc_demos, state = self._start(state)
        self.labels.restore(state)
        if cfg.method != "bc_only":
            data = self._load_labelled()
            for r in range(int(state["completed_round"]) + 1, cfg.rounds + 1):
                bundle, reward_model = self._round(r, bundle, reward_model, bc_demos, data, state)
        bundle.close()
        if cfg.uses_labels and selection_missing(self.out, cfg):
            select_by_learned_reward(self.out, cfg, log=self.log)
        self.events.finished(self.out, state)
        return self.out / "metrics.csv"

    def _ppo_config(self) -> Any:
        from trainer.envs import TRAINING_HORIZON
        from trainer.ppo import PPOConfig

        cfg = self.config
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
            reward_disagreement=cfg.reward_disagreement,
        )

    def _start(self, state: dict[str, Any] | None) -> tuple[Any, Any, Demos | None, dict[str, Any]]:
        """Round 0 (BC or a random policy, evaluated) or the state of the last finished round."""
        from trainer.bc import BCConfig, clone
        from trainer.ppo import load_bundle, new_bundle
        from trainer.reward_model import RewardModel

        cfg = self.config
        self._clock = time.perf_counter()
        if state is not None:
            done = int(state["completed_round"])
            self.log(f"resuming {self.out} after round {done}")
            self._drop_rows_after(done)
            self._clock -= float(state["wall_time_s"])
            ckpt = self.ckpt_dir / f"round_{done:03d}"
            bundle = load_bundle(ckpt, cfg.env_id, seed=cfg.seed + done, config=self._ppo_config())
            rm_dir = ckpt / "reward_model"
            reward_model = RewardModel.load(rm_dir) if (rm_dir / "reward_model.json").exists() else None
            demos_path = self.out / "bc_demos.npz"
            return bundle, reward_model, Demos.load(demos_path) if demos_path.exists() else None, state

        bc_demos: Demos | None = None
        seconds: dict[str, float] = {}
        expert, rand = reference_returns(cfg)
        if cfg.method == "pref_only":
            bundle = new_bundle(cfg.env_id, seed=cfg.seed, config=self._ppo_config())
            bundle.save(self.ckpt_dir / "round_000")
        else:
            _, bc_demos, _ = load_demos(cfg)
            self.log(f"BC on {len(bc_demos.obs)} demo transitions ({bc_demos.n_episodes} windows)")
            t_bc = time.perf_counter()
            extra = None
            if cfg.norm_random_steps > 0:
                from trainer.rollout import random_action_states

                extra = random_action_states(cfg.env_id, cfg.norm_random_steps, seed=cfg.seed)
            bundle, report = clone(
                bc_demos,
                cfg.env_id,
                self.ckpt_dir / "round_000",
                seed=cfg.seed,
                config=BCConfig(
                    n_updates=cfg.bc_updates, batch_size=cfg.bc_batch_size, log_std_scaled=cfg.bc_std_scaled
                ),
                ppo_config=self._ppo_config(),
                extra_obs=extra,
            )
            bc_demos.save(self.out / "bc_demos.npz")
            self.log(f"BC done: train loss {report.train_loss:.4g} in {report.seconds:.1f}s")
            seconds["bc"] = time.perf_counter() - t_bc
        t_eval = time.perf_counter()
        mean, std = evaluate_bundle(bundle, cfg.env_id, cfg.eval_episodes, seed=EVAL_SEED)
        seconds["evaluate"] = time.perf_counter() - t_eval
        row = {
            "round": 0,
            "method": cfg.method,
            "env_steps": 0,
            "labels": 0,
            "usable_labels": 0,
            "true_return_mean": mean,
            "true_return_std": std,
            "normalized_return": normalized_return(mean, expert, rand),
            "wall_time_s": time.perf_counter() - self._clock,
            **{f"seconds_{k}": v for k, v in seconds.items()},
        }
        self._append_metrics(row)
        self.log(f"round 0: true return {mean:.1f} ± {std:.1f}")
        state = {
            "completed_round": 0,
            "wall_time_s": row["wall_time_s"],
            "expert_return": expert,
            "random_return": rand,
        }
        self._write_state(state)
        self.events.round_done(0, row, state)
        return bundle, None, bc_demos, state

    def _label_and_fit(
        self,
        r: int,
        bundle: Any,
        reward_model: Any,
        data: LabelledData,
        rng: np.random.Generator,
        bc_demos: Demos | None = None,
    ) -> tuple[Any, dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
        """Segments of the current policy → pairs → teacher labels → reward refit."""
        from trainer.reward_model import return_correlation

        cfg = self.config
        n_pairs = round_quota(cfg.round_labels(), r, data.n_usable)
        t0 = time.perf_counter()
        round_segs = make_round_segments(
            bundle,
            cfg.env_id,
            segments_per_round(cfg, n_pairs),
            seed=int(rng.integers(2**31 - 1)),
            round_index=r,
            checkpoint=f"round_{r - 1:03d}",
            skip_fallen=cfg.skip_fallen_windows,
            seconds=cfg.segment_seconds,
        )
        seconds = {"rollout": time.perf_counter() - t0}

        def preview(answers: Sequence[Answer]) -> Any:
            return self._preview_fit(r, answers, reward_model, data, rng, self.labels.round_segments(r, round_segs))

        answers = self.labels.collect(r, round_segs, n_pairs, reward_model, rng, preview)
        choices = [a.choice for a in answers]
        label_rows = data.add_answers(r, answers, rng, cfg.val_fraction, self.segments_dir)
        round_segs = self.labels.round_segments(r, round_segs)
        auto_rows: list[dict[str, Any]] = []
        if cfg.demo_prefs > 0 and bc_demos is not None:
            segs, auto_pairs = demo_comparisons(bc_demos, round_segs, cfg.demo_prefs, rng)
            auto_rows = data.add_round(
                r,
                segs,
                auto_pairs,
                ["left"] * len(auto_pairs),
                rng,
                0.0,
                self.segments_dir,
                prefix="demo",
                counted=False,
            )
        counts = {c: choices.count(c) for c in CHOICES if choices.count(c)}
        if not data.prefs:
            raise RuntimeError(
                f"round {r}: no usable label yet ({counts}); the teacher skipped everything — check its thresholds"
            )
        val = data.val_mask if any(data.val_mask) and not all(data.val_mask) else None
        t0 = time.perf_counter()
        reward_model, fit = fit_reward(
            reward_model,
            data.segments,
            data.prefs,
            rng=rng,
            val_mask=val,
            recent_segments=round_segs,
            ensemble_size=cfg.ensemble_size,
            epochs=cfg.reward_epochs,
            log_path=self.out / "reward_fit.csv",
            round_index=r,
            seed=cfg.seed,
        )
        seconds["fit"] = time.perf_counter() - t0
        row = {
            "reward_val_acc": fit.val_acc,
            "reward_val_loss": fit.val_loss,
            "train_loss": fit.train_loss,
            "return_corr": return_correlation(reward_model, round_segs),
            "segment_true_return_mean": float(np.mean([s.true_return for s in round_segs])),
            **{f"seconds_{k}": v for k, v in seconds.items()},
        }
        self.log(
            f"round {r}: {len(choices)} labels {counts}, reward val acc {fit.val_acc:.2f}, corr {row['return_corr']:.2f}"
        )
        return reward_model, row, label_rows, auto_rows

    def _preview_fit(
        self,
        r: int,
        answers: Sequence[Answer],
        reward_model: Any,
        data: LabelledData,
        rng: np.random.Generator,
        round_segs: list[Segment],
    ) -> Any:
        """A quick version of the fit round ``r`` will make with ``answers`` (a quarter of
        its epochs, from the same start), on copies: the run's labels, generator, reward
        model and torch's random state are left as they were, so the round's own fit
        (when its labels are in) is the one it always was."""
        import copy

        import torch

        cfg = self.config
        trial = data.copy()
        trial_rng = copy.deepcopy(rng)
        with torch.random.fork_rng(devices=[]):
            trial.add_answers(r, answers, trial_rng, cfg.val_fraction, self.segments_dir)
            if not trial.prefs:
                return None
            val = trial.val_mask if any(trial.val_mask) and not all(trial.val_mask) else None
            _, fit = fit_reward(
                copy.deepcopy(reward_model),
                trial.segments,
                trial.prefs,
                rng=trial_rng,
                val_mask=val,
                recent_segments=round_segs,
                ensemble_size=cfg.ensemble_size,
                epochs=max(1, cfg.reward_epochs // 4),
                round_index=r,
                seed=cfg.seed,
            )
        return fit

    def _round(
        self,
        r: int,
        bundle: Any,
        reward_model: Any,
        bc_demos: Demos | None,
        data: LabelledData,
        state: dict[str, Any],
    ) -> tuple[Any, Any]:
        """One round: (labels and reward refit) → PPO → evaluation → metrics and checkpoint."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, r])
        row: dict[str, Any] = {"round": r, "method": cfg.method}
        label_rows: list[dict[str, Any]] = []
        auto_rows: list[dict[str, Any]] = []
        uses_prefs = cfg.uses_labels
        if uses_prefs:
            reward_model, fit_row, label_rows, auto_rows = self._label_and_fit(
                r, bundle, reward_model, data, rng, bc_demos if cfg.method == "bc_pref" else None
            )
            row.update(fit_row)
            if cfg.rollback and r >= 3:
                bundle = self._maybe_roll_back(r, bundle, reward_model, data)
        ckpt = self.ckpt_dir / f"round_{r:03d}"
        if cfg.ppo_lr_anneal:
            anneal_learning_rate(bundle.model, cfg.ppo_lr, cfg.steps)
        bc_term = cfg.method == "bc_pref" or (cfg.method == "true_reward" and cfg.true_reward_bc_term)
        self.log(f"round {r}: PPO for {cfg.round_steps()} steps")
        t0 = time.perf_counter()
        bundle = ppo_round(
            bundle,
            reward_model if uses_prefs else None,
            cfg.env_id,
            cfg.round_steps(),
            seed=cfg.seed + r,
            value_warmup_timesteps=cfg.value_warmup_timesteps if r == 1 else cfg.value_rewarmup_timesteps,
            bc_demos=bc_demos if bc_term else None,
            bc_coef=cfg.bc_coef,
            bc_decay_timesteps=int(cfg.bc_decay_fraction * cfg.steps),
            bc_floor=cfg.bc_floor,
            out_dir=ckpt,
        )
        row["seconds_ppo"] = time.perf_counter() - t0
        self._append_ppo_stats(r, bundle)
        if reward_model is not None:
            reward_model.save(ckpt / "reward_model")
        t0 = time.perf_counter()
        mean, std = evaluate_bundle(bundle, cfg.env_id, cfg.eval_episodes, seed=EVAL_SEED)
        row["seconds_evaluate"] = time.perf_counter() - t0
        expert = state.get("expert_return")
        row.update(
            env_steps=int(bundle.model.num_timesteps),
            labels=data.n_labels,
            usable_labels=len(data.prefs),
            true_return_mean=mean,
            true_return_std=std,
            normalized_return=normalized_return(mean, expert, state.get("random_return")),
            wall_time_s=time.perf_counter() - self._clock,
        )
        # Labels, metrics, then the state: a crash before the state is written reruns the round.
        if label_rows:
            self._append_labels(label_rows)
        if auto_rows:
            self._append_labels(auto_rows, "auto_labels.csv")
        self._append_metrics(row)
        state.update(completed_round=r, wall_time_s=row["wall_time_s"], **self.labels.state())
        self._write_state(state)
        self.events.round_done(r, row, state)
        self.log(f"round {r}: {row['env_steps']} steps, true return {mean:.1f} ± {std:.1f} ({row['wall_time_s']:.0f}s)")
        return bundle, reward_model

    def _maybe_roll_back(self, r: int, bundle: Any, reward_model: Any, data: LabelledData) -> Any:
        """Round ``r``'s segments come from the policy after round r−1 (checkpoint r−1),
        round r−1's from the policy after round r−2: if the newer scores clearly worse
        under the current reward model, PPO continues from checkpoint r−2."""
        from trainer.ppo import load_bundle

        new, old = data.round_segments(r), data.round_segments(r - 1)
        if len(new) < 2 or len(old) < 2:
            return bundle
        a, b = reward_model.predicted_returns(new), reward_model.predicted_returns(old)
        se = math.sqrt(float(np.var(a, ddof=1)) / len(a) + float(np.var(b, ddof=1)) / len(b))
        worse = float(np.mean(a)) < float(np.mean(b)) - 2.0 * se
        append_csv(
            self.out / "rollbacks.csv",
            ["round", "score_new", "score_old", "stderr", "rolled_back"],
            [{"round": r, "score_new": float(np.mean(a)), "score_old": float(np.mean(b)), "stderr": se,
              "rolled_back": int(worse)}],
        )  # fmt: skip
        if not worse:
            return bundle
        steps = int(bundle.model.num_timesteps)
        bundle.close()
        restored = load_bundle(
            self.ckpt_dir / f"round_{r - 2:03d}",
            self.config.env_id,
            seed=self.config.seed + r,
            config=self._ppo_config(),
        )
        restored.model.num_timesteps = steps  # the discarded round's steps were spent
        self.log(
            f"round {r}: rolled back to round {r - 2}'s policy (learned-reward score of its segments "
            f"{np.mean(b):.2f} vs {np.mean(a):.2f} for round {r - 1}'s, ± {se:.2f})"
        )
        return restored


def round_quota(schedule: list[int], r: int, used: int) -> int:
    """Usable labels round ``r`` asks for: its share of the budget, less whatever earlier
    rounds got beyond theirs (labellers answering at once can pass a round's quota), so
    the run never uses more than its budget."""
    over = max(0, used - sum(schedule[: r - 1]))
    return max(0, schedule[r - 1] - over)


@dataclass
class LabelledData:
    """Every labelled segment and usable preference so far (what the reward model fits)."""

    segments: list[Segment] = field(default_factory=list)
    index: dict[str, int] = field(default_factory=dict)  # segment file name → position
    prefs: list[tuple[int, int, float]] = field(default_factory=list)
    val_mask: list[bool] = field(default_factory=list)
    n_labels: int = 0
    n_usable: int = 0  # usable labels (left, right, equal) counted against the budget

    def copy(self) -> LabelledData:
        """A copy that can take more labels without changing this one (segments shared)."""
        return LabelledData(
            list(self.segments), dict(self.index), list(self.prefs), list(self.val_mask), self.n_labels, self.n_usable
        )

    def _add_label(self, left: str, right: str, choice: str, is_val: bool, counted: bool = True) -> float | None:
        self.n_labels += int(counted)
        target = preference_target(choice, self.index[left], self.index[right])
        if target is None:
            return None
        self.n_usable += int(counted)
        self.prefs.append(target)
        self.val_mask.append(is_val)
        return target[2]

    def round_segments(self, r: int) -> list[Segment]:
        """The labelled policy segments of round ``r`` (automatic demo pairs left out)."""
        prefix = f"r{r:03d}_"
        return [
            self.segments[i]
            for name, i in self.index.items()
            if name.startswith(prefix) and name[len(prefix) :][:1].isdigit()
        ]

    def add_row(self, row: dict[str, str], segments_dir: Path, counted: bool = True) -> None:
        """Re-add one saved ``labels.csv`` row (on resume)."""
        for name in (row["left"], row["right"]):
            if name not in self.index:
                self.index[name] = len(self.segments)
                self.segments.append(Segment.load(segments_dir / name))
        self._add_label(row["left"], row["right"], row["choice"], row["is_val"] == "1", counted)

    def add_round(
        self,
        r: int,
        round_segs: Sequence[Segment],
        pairs: Sequence[tuple[int, int]],
        choices: Sequence[str],
        rng: np.random.Generator,
        val_fraction: float,
        segments_dir: Path,
        *,
        prefix: str = "",
        counted: bool = True,
    ) -> list[dict[str, Any]]:
        """Add labels of pairs of ``round_segs`` (named ``r<round>_<prefix><index>``)."""
        answers = [
            Answer(
                f"r{r:03d}_{prefix}{i:03d}.npz", f"r{r:03d}_{prefix}{j:03d}.npz", choice, round_segs[i], round_segs[j]
            )
            for (i, j), choice in zip(pairs, choices)
        ]
        return self.add_answers(r, answers, rng, val_fraction, segments_dir, counted=counted)

    def add_answers(
        self,
        r: int,
        answers: Sequence[Answer],
        rng: np.random.Generator,
        val_fraction: float,
        segments_dir: Path,
        *,
        counted: bool = True,
    ) -> list[dict[str, Any]]:
        """Add a round's answers (saving segments not saved yet); returns the ``labels.csv`` rows.

        The validation rule, the one both paths follow: each label is held out with
        probability ``val_fraction``, drawn here from the round's generator in the order
        the labels came, once, and kept. ``counted=False`` adds preferences that are not
        labels (automatic ones)."""
        rows = []
        for answer in answers:
            segs = []
            for name, seg in ((answer.left, answer.left_segment), (answer.right, answer.right_segment)):
                if name not in self.index:
                    path = segments_dir / name
                    if seg is None:
                        seg = Segment.load(path)
                    elif not path.exists():
                        seg.save(path)
                    self.index[name] = len(self.segments)
                    self.segments.append(seg)
                segs.append(self.segments[self.index[name]])
            is_val = bool(rng.random() < val_fraction) if val_fraction > 0 else False
            target = self._add_label(answer.left, answer.right, answer.choice, is_val, counted)
            rows.append(
                {
                    "round": r,
                    "left": answer.left,
                    "right": answer.right,
                    "choice": answer.choice,
                    "target": "" if target is None else target,
                    "is_val": int(is_val),
                    "left_true_return": segs[0].true_return,
                    "right_true_return": segs[1].true_return,
                }
            )
        return rows


@dataclass
class Answer:
    """One label as the loop sees it: the two segments by name (relative to the run's
    ``segments/``), the left one first, and the choice. A segment not given is loaded."""

    left: str
    right: str
    choice: str
    left_segment: Segment | None = None
    right_segment: Segment | None = None


Preview = Callable[[Sequence["Answer"]], Any]
"""Fits a copy of the reward model on the run's labels plus a round's answers so far;
returns the fit's report (``FitReport``) or None where no answer is usable yet."""


class LabelSource:
    """Where a round's labels come from. ``collect`` gets the round's segments (rolled
    from the policy the previous round left) and the number of usable labels the round
    asks for, and returns the answers; ``state``/``restore`` carry what the source must
    remember across rounds into the run's state file."""

    def collect(
        self,
        r: int,
        segments: list[Segment],
        n: int,
        reward_model: Any,
        rng: np.random.Generator,
        preview: Preview | None = None,
    ) -> list[Answer]:
        """``preview``, where given, fits a throwaway reward model on the labels so far plus
        the answers passed to it, leaving the run as it was: a source whose labels arrive
        slowly calls it while it waits, so each label is used within seconds."""
        raise NotImplementedError

    def round_segments(self, r: int, rolled: list[Segment]) -> list[Segment]:
        """The segments round ``r``'s labels are about (what ``collect`` was given)."""
        return rolled

    def state(self) -> dict[str, Any]:
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        """Called once at the start with the run's state (after its last complete round)."""


class TeacherLabels(LabelSource):
    """The in-process source: pairs chosen among the round's segments (where the reward
    ensemble disagrees most), labelled at once by a synthetic teacher. Pairs are asked
    until the round has its usable labels (a teacher that skips gets more pairs)."""

    def __init__(self, config: LearningSettings) -> None:
        from trainer.teachers import make_teacher

        self.config = config
        self.teacher = make_teacher(config.teacher, **config.teacher_params)

    def collect(
        self,
        r: int,
        segments: list[Segment],
        n: int,
        reward_model: Any,
        rng: np.random.Generator,
        preview: Preview | None = None,
    ) -> list[Answer]:
        cfg = self.config
        strategy = cfg.query_strategy if reward_model is not None else "uniform"
        # B-Pref's margin: the expected return of one segment under the current policy.
        self.teacher.set_margin(float(np.mean([s.true_return for s in segments])))
        pairs: list[tuple[int, int]] = []
        choices: list[str] = []
        while sum(c in USABLE_CHOICES for c in choices) < n:
            want = n - sum(c in USABLE_CHOICES for c in choices)
            new = choose_pairs(
                reward_model, segments, want, rng=rng, strategy=strategy, candidates_factor=cfg.candidates_factor,
                exclude=set(pairs),
            )  # fmt: skip
            if not new:
                break  # every pair of the round asked: the round goes on with what it has
            pairs += new
            choices += label_pairs(self.teacher, segments, new, rng)
        return [
            Answer(f"r{r:03d}_{i:03d}.npz", f"r{r:03d}_{j:03d}.npz", c, segments[i], segments[j])
            for (i, j), c in zip(pairs, choices)
        ]


class RunEvents:
    """What a run tells the world besides its files (the worker: database rows)."""

    def round_done(self, r: int, row: dict[str, Any], state: dict[str, Any]) -> None:
        """Round ``r`` (0: the starting policy) is complete: its metrics row and the state."""

    def finished(self, out: Path, state: dict[str, Any]) -> None:
        """Every round is done and the policy to ship is picked (``selection.json``)."""


def ppo_reward_returns(
    model: Any, segments: Sequence[Segment], *, fallen_reward: float | None, disagreement: float = 0.0
) -> np.ndarray:
    """(S,) each segment's return under the reward PPO trains on: the model's normalised
    step reward (less ``disagreement`` × the members' disagreement), and ``fallen_reward``
    (when not None) on every step from the one the true env would have ended the episode
    on (``Segment.meta["fell_at"]``, written by ``trainer.rollout``)."""
    out = np.empty(len(segments))
    for i, seg in enumerate(segments):
        r = model.step_rewards(seg.obs, seg.actions, normalized=True, disagreement=disagreement)
        fell_at = seg.meta.get("fell_at")
        if fallen_reward is not None and fell_at is not None:
            r[int(fell_at) :] = fallen_reward
        out[i] = float(np.sum(r))
    return out


def whole_episodes(bundle: Any, env_id: str, n_episodes: int, *, seed: int, steps: int) -> list[Segment]:
    """``n_episodes`` deterministic training-env episodes of ``steps`` steps (falls
    included, each marked ``fell_at``), episode k's seed drawn from ``seed``: what a
    policy is judged on when one is picked without the true reward."""
    from trainer.rollout import collect_segments

    return collect_segments(
        bundle.model, env_id, n_episodes, seed=seed, obs_normalizer=bundle.vecnorm, deterministic=True,
        seg_len=steps, horizon=steps,
    )  # fmt: skip


def ppo_pick_differs(config: LearningSettings) -> bool:
    """Whether the reward PPO saw can rank checkpoints otherwise than the model's raw
    return does: with the same horizon for every episode, normalising alone cannot."""
    return config.fallen_learned_reward is not None or config.reward_disagreement > 0


def true_episode_steps(env_id: str) -> int | None:
    """The true env's time limit (1,000 steps on Hopper-v5): the episodes returns are
    reported on, and what a shipped policy has to stay up for."""
    import gymnasium as gym

    return gym.spec(env_id).max_episode_steps


def pick_episode_steps(env_id: str, horizon: int) -> int:
    """How long a pick's episodes run: the true env's time limit, at least ``horizon``."""
    return max(horizon, true_episode_steps(env_id) or horizon)


def selection_missing(out: str | Path, config: LearningSettings) -> bool:
    """A finished preference run's choice of policy is not (fully) made: no
    ``selection.json``, or one from before the pick by PPO's reward where that pick
    can differ. Either is made only where every round's policy is here to replay."""
    out = Path(out)
    path = out / SELECTION_FILE
    if path.exists():
        if not ppo_pick_differs(config):
            return False
        try:
            pick = json.loads(path.read_text()).get("ppo_reward_pick")
            if pick and pick.get("episode_steps") == true_episode_steps(config.env_id):
                return False
        except (OSError, ValueError, AttributeError):
            pass
        last = config.rounds
        ckpts = out / "checkpoints"
        return all((ckpts / f"round_{r:03d}" / "policy.zip").exists() for r in range(last + 1))
    return True


def select_by_learned_reward(
    out: str | Path, config: LearningSettings, *, n_episodes: int = 5, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Pick the run's policy without the true reward: every round's checkpoint plays
    ``n_episodes`` deterministic training-env episodes (the fixed horizon, falls
    included), the final reward model scores them, and the best-scoring checkpoint is
    evaluated on the true env like the rounds were. Writes ``selection.json``.

    Two scores: the model's raw return over each episode's first training-horizon steps
    (``scores``, ``round``) and, where they can differ
    (``ppo_pick_differs``), the return under the reward PPO trained on over the true
    env's whole time limit (``ppo_reward_pick``): after a fall that reward is
    ``fallen_learned_reward``, where the raw model guesses at states no label was about
    (no segment after a fall is labelled), so a checkpoint that falls scores what PPO was
    told such steps are worth; and the episodes run as long as the evaluation's, since a
    policy can stay up for the 400 training steps and fall before 1,000."""
    from trainer.ppo import load_bundle
    from trainer.reward_model import RewardModel

    out = Path(out)
    ckpts = out / "checkpoints"
    state = json.loads((out / STATE_FILE).read_text())
    last = int(state["completed_round"])
    model = RewardModel.load(ckpts / f"round_{last:03d}" / "reward_model")
    scores: list[float] = []
    ppo_scores: list[float] = []
    falls: list[int] = []
    both = ppo_pick_differs(config)
    for r in range(last + 1):
        bundle = load_bundle(ckpts / f"round_{r:03d}", config.env_id, seed=SELECT_SEED)
        horizon = bundle.config.horizon
        # The same deterministic episodes, run on to the true limit: their first `horizon`
        # steps are the training-horizon episodes the raw pick has always scored.
        steps = pick_episode_steps(config.env_id, horizon) if both else horizon
        episodes = whole_episodes(bundle, config.env_id, n_episodes, seed=SELECT_SEED + r, steps=steps)
        bundle.close()
        heads = [replace(e, obs=e.obs[:horizon], actions=e.actions[:horizon]) for e in episodes]
        scores.append(float(np.mean(model.predicted_returns(heads))))
        if both:
            ppo_scores.append(
                float(np.mean(ppo_reward_returns(
                    model, episodes, fallen_reward=config.fallen_learned_reward, disagreement=config.reward_disagreement
                )))
            )  # fmt: skip
            falls.append(sum("fell_at" in e.meta for e in episodes))
    expert, rand = state.get("expert_return"), state.get("random_return")
    evaluated: dict[int, tuple[float, float]] = {}

    def evaluate_round(r: int) -> tuple[float, float]:
        if r not in evaluated:
            bundle = load_bundle(ckpts / f"round_{r:03d}", config.env_id, seed=SELECT_SEED)
            evaluated[r] = evaluate_bundle(bundle, config.env_id, config.eval_episodes, seed=EVAL_SEED)
            bundle.close()
        return evaluated[r]

    best = int(np.argmax(scores))
    mean, std = evaluate_round(best)
    result: dict[str, Any] = {
        "round": best,
        "scores": scores,
        "true_return_mean": mean,
        "true_return_std": std,
        "normalized_return": normalized_return(mean, expert, rand),
        "reward_model_round": last,
        "episodes_per_round": n_episodes,
    }
    if both:
        ppo_best = int(np.argmax(ppo_scores))
        p_mean, p_std = evaluate_round(ppo_best)
        result["ppo_reward_pick"] = {
            "round": ppo_best,
            "scores": ppo_scores,
            "true_return_mean": p_mean,
            "true_return_std": p_std,
            "normalized_return": normalized_return(p_mean, expert, rand),
            "episode_steps": steps,
            "falls_per_round": falls,
        }
        log(f"by the reward PPO trained on: round {ppo_best}'s policy, true return {p_mean:.1f} ± {p_std:.1f}")
    atomic_write_bytes(out / SELECTION_FILE, json.dumps(result, indent=2).encode())
    log(f"selected round {best}'s policy by the learned reward: true return {mean:.1f} ± {std:.1f}")
    return result


def demo_comparisons(
    demos: Demos, segments: Sequence[Segment], n: int, rng: np.random.Generator
) -> tuple[list[Segment], list[tuple[int, int]]]:
    """``n`` (demo window, policy window) pairs of equal length, the demo first.

    The length is the shorter of the demo episodes (windows) and the policy segments;
    each pair takes a random window of a random demo episode and of a random segment.
    Returns the segments (demo windows, then policy windows) and the index pairs.
    """
    spans = [s for s in demos.episodes() if s.stop > s.start]
    length = min(min(s.stop - s.start for s in spans), min(seg.n_steps for seg in segments))
    env_id = segments[0].env_id
    demo_segs: list[Segment] = []
    policy_segs: list[Segment] = []
    for _ in range(n):
        span = spans[int(rng.integers(len(spans)))]
        start = span.start + int(rng.integers(span.stop - span.start - length + 1))
        window = slice(start, start + length)
        demo_segs.append(
            Segment(
                obs=demos.obs[window],
                actions=demos.actions[window],
                true_rewards=np.nan_to_num(demos.rewards[window]),
                qpos=np.zeros((length, 0)),
                qvel=np.zeros((length, 0)),
                env_id=env_id,
                meta={"source": "demo", "start": int(start)},
            )
        )
        seg = segments[int(rng.integers(len(segments)))]
        k = int(rng.integers(seg.n_steps - length + 1))
        policy_segs.append(
            Segment(
                obs=seg.obs[k : k + length],
                actions=seg.actions[k : k + length],
                true_rewards=seg.true_rewards[k : k + length],
                qpos=seg.qpos[k : k + length],
                qvel=seg.qvel[k : k + length],
                env_id=env_id,
                meta=dict(seg.meta, source="policy-window", window_start=k),
            )
        )
    return demo_segs + policy_segs, [(i, n + i) for i in range(n)]


def run(config: LearningSettings, out: str | Path, log: Callable[[str], None] = print) -> Path:
    """Run or resume ``config`` in ``out``; returns the metrics CSV path."""
    return Run(config, out, log=log).run()
