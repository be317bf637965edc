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

This module is the ``Run`` that puts the loop's pieces together; each piece is a module
of ``trainer.loop``: the run directory's files (``rundir``), the start (``start``), the
round's segments (``segments``), label sources (``sources``), the labels so far
(``labelled``), the reward fit (``reward``), the PPO round (``ppo_round``), the
evaluation (``evaluation``), the events (``events``) and the pick (``pick``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.choices import CHOICES
from app.contract.settings import LearningSettings
from trainer.loop.evaluation import EVAL_SEED, evaluate_bundle, normalized_return
from trainer.loop.events import RunEvents
from trainer.loop.labelled import LabelledData, round_quota
from trainer.loop.pick import select_by_learned_reward, selection_missing
from trainer.loop.ppo_round import anneal_learning_rate, ppo_config, ppo_round
from trainer.loop.reward import fit_reward, preview_fit
from trainer.loop.rundir import RunFiles
from trainer.loop.segments import make_round_segments, segments_per_round
from trainer.loop.sources import Answer, LabelSource, TeacherLabels
from trainer.loop.start import reference_returns, starting_policy
from trainer.timing import timed
from trainer.types import Demos

# What callers of ``trainer.run`` read besides the loop (the benchmark grid reads run
# directories): defined in ``trainer.loop``, named here too.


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
        self.files = RunFiles(self.out)
        self.segments_dir = self.files.segments_dir
        self.ckpt_dir = self.files.ckpt_dir
        self.labels = labels if labels is not None else TeacherLabels(config)
        self.events = events if events is not None else RunEvents()

    def run(self, until_round: int | None = None) -> Path:
        """Run (or resume) every round, or up to ``until_round`` (then stop as if cut off
        there: running again resumes after it); returns the path of metrics.csv."""
        import torch

        torch.set_num_threads(1)
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        state = self.files.check_resume(cfg.dump())
        self.files.write_config(cfg.dump())
        bundle, reward_model, bc_demos, state = self._start(state)
        self.labels.restore(state)
        if cfg.method != "bc_only":
            data = self.files.load_labelled(cfg.slight_preference_target)
            last = cfg.rounds if until_round is None else min(cfg.rounds, until_round)
            for r in range(int(state["completed_round"]) + 1, last + 1):
                bundle, reward_model = self._round(r, bundle, reward_model, bc_demos, data, state)
            if last < cfg.rounds:
                bundle.close()
                self.log(f"stopped after round {last} of {cfg.rounds}; run again without it to continue")
                return self.out / "metrics.csv"
        bundle.close()
        if cfg.uses_labels and selection_missing(self.out, cfg):
            select_by_learned_reward(self.out, cfg, log=self.log)
        self.events.finished(self.out, state)
        return self.out / "metrics.csv"

    def _start(self, state: dict[str, Any] | None) -> tuple[Any, Any, Demos | None, dict[str, Any]]:
        """Round 0 (BC or a random policy, evaluated) or the state of the last finished round."""
        cfg = self.config
        self._clock = time.perf_counter()
        if state is not None:
            return self._resume(state)
        seconds: dict[str, float] = {}
        expert, rand = reference_returns(cfg)
        bundle, bc_demos = starting_policy(
            cfg, self.ckpt_dir / "round_000", self.out / "bc_demos.npz", ppo_config(cfg), seconds, self.log
        )
        with timed(seconds, "evaluate"):
            mean, std = evaluate_bundle(bundle, cfg.env_id, cfg.eval_episodes, seed=EVAL_SEED)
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
        self.files.append_metrics(row)
        self.log(f"round 0: true return {mean:.1f} ± {std:.1f}")
        state = {
            "completed_round": 0,
            "wall_time_s": row["wall_time_s"],
            "expert_return": expert,
            "random_return": rand,
        }
        self.files.write_state(state)
        self.events.round_done(0, row, state)
        return bundle, None, bc_demos, state

    def _resume(self, state: dict[str, Any]) -> tuple[Any, Any, Demos | None, dict[str, Any]]:
        """The policy, reward model and BC demos of the last finished round."""
        from trainer.ppo import load_bundle
        from trainer.reward_model import RewardModel

        cfg = self.config
        done = int(state["completed_round"])
        self.log(f"resuming {self.out} after round {done}")
        self.files.drop_rows_after(done)
        self._clock -= float(state["wall_time_s"])
        ckpt = self.ckpt_dir / f"round_{done:03d}"
        bundle = load_bundle(ckpt, cfg.env_id, seed=cfg.seed + done, config=ppo_config(cfg))
        rm_dir = ckpt / "reward_model"
        reward_model = RewardModel.load(rm_dir) if (rm_dir / "reward_model.json").exists() else None
        demos_path = self.out / "bc_demos.npz"
        return bundle, reward_model, Demos.load(demos_path) if demos_path.exists() else None, state

    def _label_and_fit(
        self,
        r: int,
        bundle: Any,
        reward_model: Any,
        data: LabelledData,
        rng: np.random.Generator,
    ) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
        """Segments of the current policy → pairs → teacher labels → reward refit."""
        from trainer.reward_model import return_correlation

        cfg = self.config
        n_pairs = round_quota(cfg.round_labels(), r, data.n_usable)
        seconds: dict[str, float] = {}
        with timed(seconds, "rollout"):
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

        def preview(answers: Sequence[Answer]) -> Any:
            segs = self.labels.round_segments(r, round_segs)
            weights = self.labels.labeller_weights()
            return preview_fit(cfg, self.segments_dir, r, answers, reward_model, data, rng, segs, weights)

        answers = self.labels.collect(r, round_segs, n_pairs, reward_model, rng, preview)
        choices = [a.choice for a in answers]
        label_rows = data.add_answers(r, answers, rng, cfg.val_fraction, self.segments_dir)
        round_segs = self.labels.round_segments(r, round_segs)
        counts = {c: choices.count(c) for c in CHOICES if choices.count(c)}
        if not data.prefs:
            raise RuntimeError(
                f"round {r}: no usable label yet ({counts}); the teacher skipped everything — check its thresholds"
            )
        val = data.val_mask if any(data.val_mask) and not all(data.val_mask) else None
        with timed(seconds, "fit"):
            reward_model, fit = fit_reward(
                reward_model,
                data.segments,
                data.prefs,
                rng=rng,
                val_mask=val,
                weights=data.weights(self.labels.labeller_weights()),
                recent_segments=round_segs,
                ensemble_size=cfg.ensemble_size,
                epochs=cfg.reward_epochs,
                log_path=self.out / "reward_fit.csv",
                round_index=r,
                seed=cfg.seed,
            )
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
        return reward_model, row, label_rows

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
        uses_prefs = cfg.uses_labels
        if uses_prefs:
            reward_model, fit_row, label_rows = self._label_and_fit(r, bundle, reward_model, data, rng)
            row.update(fit_row)
        ckpt = self.ckpt_dir / f"round_{r:03d}"
        if cfg.ppo_lr_anneal:
            anneal_learning_rate(bundle.model, cfg.ppo_lr, cfg.steps)
        bc_term = cfg.method == "bc_pref" or (cfg.method == "true_reward" and cfg.true_reward_bc_term)
        self.log(f"round {r}: PPO for {cfg.round_steps()} steps")
        seconds: dict[str, float] = {}
        with timed(seconds, "ppo"):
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
        self.files.append_ppo_stats(r, bundle)
        if reward_model is not None:
            reward_model.save(ckpt / "reward_model")
        with timed(seconds, "evaluate"):
            mean, std = evaluate_bundle(bundle, cfg.env_id, cfg.eval_episodes, seed=EVAL_SEED)
        row.update({f"seconds_{k}": v for k, v in seconds.items()})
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
            self.files.append_labels(label_rows)
        self.files.append_metrics(row)
        state.update(completed_round=r, wall_time_s=row["wall_time_s"], **self.labels.state())
        self.files.write_state(state)
        self.events.round_done(r, row, state)
        self.log(f"round {r}: {row['env_steps']} steps, true return {mean:.1f} ± {std:.1f} ({row['wall_time_s']:.0f}s)")
        return bundle, reward_model


def run(
    config: LearningSettings, out: str | Path, log: Callable[[str], None] = print, *, until_round: int | None = None
) -> Path:
    """Run or resume ``config`` in ``out`` (up to ``until_round``); returns the metrics CSV path."""
    return Run(config, out, log=log).run(until_round)
