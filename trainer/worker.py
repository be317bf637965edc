"""The trainer worker: the design's trainer loop, run against the database.

Per experiment, one worker at a time (a lease in ``worker_state``) walks these stages,
each of which writes its output atomically before the stage is marked done in
``<data>/experiments/<id>/state.json``, so a worker killed at any point continues from
the last complete step when started again:

``bc``       clone the experiment's demos into policy 0 (skipped if it exists)
``publish``  roll out policy r → segments (one atomic directory) → MP4 clips → clip rows
             (idempotent by key) → comparison rows (idempotent by clip pair), ranked by
             the ensemble's disagreement once a reward model exists
``wait``     until ≥ ``labels_per_round`` new usable labels (``first_round_labels`` on
             the cloned policy's clips: on Hopper-v5 at least 25 unless set; or the
             timeout with at least ``min_labels``), topping the queue up from the
             current clips meanwhile
``fit``      refit the reward ensemble on every usable label up to a frozen label id, then
             score policies 0..r by it over deterministic whole episodes (rolled once
             per policy) → ``best_policy.json``
             (the policy to ship: ``preflab policy export --best``)
``ppo``      PPO from policy r on the normalised learned reward → policy r+1, evaluate it

Labels are read by id cursor: a poll is one indexed ``COUNT`` over ``label.id > cursor``.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import random
import shutil
import socket
import threading
import time
import uuid
from dataclasses import dataclass, fields
from pathlib import Path
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Callable

import numpy as np
from sqlalchemy import delete, exists, func, select, update
from sqlalchemy.exc import IntegrityError

from app.db import Database
from app.models import Assignment, Clip, Comparison, Experiment, Label, Metric, Round, WorkerState, utcnow
from trainer.defaults import (
    LEARNED,
    PRODUCT_PPO_LR,
    fallen_reward_setting,
    first_round_labels_setting,
    lr_anneal_setting,
    product_setting,
)
from trainer.files import atomic_write_bytes
from trainer.labels import SKIP, preference_target
from trainer.types import Segment

log = logging.getLogger("preflab.worker")

USABLE = ("left", "right", "equal")
STAGES = ("bc", "publish", "wait", "fit", "ppo")
BEST_POLICY_FILE = "best_policy.json"
PICK_METHOD = "learned reward PPO trains on, over whole deterministic episodes"
PICK_EPISODES = 5
"""Deterministic episodes, each as long as the true env's, that every policy is judged on."""
PICK_SEED = 20_000


def experiment_dir(data_dir: Path | str, experiment_id: int) -> Path:
    """Where the worker keeps one experiment's state, policies, reward models and segments
    (``<data>/experiments/<id>``); ``preflab policy export`` finds policies through it."""
    return Path(data_dir).resolve() / "experiments" / str(experiment_id)


def round_policy_dir(root: Path, r: int) -> Path:
    """Round r's policy directory under an experiment directory (policy 0 is the BC clone)."""
    return root / "policies" / f"round_{r:03d}"


class WorkerLockedError(RuntimeError):
    """Another live worker holds this experiment."""


class LostLeaseError(RuntimeError):
    """This worker's lease was taken over (it stalled past the lease); it must stop."""


class DiskFullError(RuntimeError):
    """The disk ran out of space while the worker wrote a file; it stopped, nothing lost."""


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


def disk_full_cause(exc: BaseException | None) -> OSError | None:
    """The "no space left" / "quota exceeded" OSError behind ``exc``, if that is what it is."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in _DISK_FULL:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


@dataclass
class WorkerConfig:
    """The experiment's trainer settings (``experiment.config`` overrides any field)."""

    seed: int = 0
    demos: str | None = None
    """Demo file; default: the bundled demos of the env."""
    n_demo_segments: int = 0
    """BC on this many demo windows of ``demo_segment_len`` (0: every demo transition)."""
    demo_segment_len: int = 60
    bc_updates: int = 1000
    bc_batch_size: int = 2000
    """The paper's BC used 10,000; 2,000 reached a better clone (3,254 vs 2,908 on the
    bundled Hopper demos) in a fifth of the time, so clips appear within a minute."""
    bc_std_scaled: bool = True
    """The policy's std after BC is 0.37 × each action's half range
    (``trainer.run.RunConfig.bc_std_scaled``; the same on Hopper, 0.15 on Humanoid)."""
    segment_seconds: float = 1.5
    segments_per_round: int = 24
    skip_fallen_windows: bool = True
    """No clip starts after the policy has fallen (``trainer.run.RunConfig.skip_fallen_windows``):
    a person has nothing to judge in two clips of a body lying still."""
    pairs_per_round: int = 40
    labels_per_pair: int = 1
    labels_per_round: int = 30
    """New usable labels (left/right/equal) that trigger a refit."""
    first_round_labels: int | None = None
    """New usable labels the first refit waits for, on the cloned policy's clips, before
    PPO first moves the policy (0: ``labels_per_round``, as every later round). None:
    ``labels_per_round``, lifted to the env's ``first_round_min_labels`` (25 on Hopper-v5,
    ``trainer.defaults.first_round_labels_setting``) but never past what the first
    round's clips can pair. The grid's case for it is in docs/trainer.md ("Labels up front")."""
    min_labels: int = 5
    label_timeout_s: float = 900.0
    """After this long waiting, refit with at least ``min_labels`` new labels."""
    max_backlog: int = 60
    """Open pairs never exceed this: the queue is not flooded with a stale policy's pairs."""
    min_backlog: int = 10
    """Below this many open pairs the worker adds pairs from the current clips."""
    query_strategy: str = "disagreement"
    candidates_factor: int = 10
    ensemble_size: int = 3
    reward_epochs: int = 40
    val_every: int = 5
    """Every n-th label (by id) is held out for reward-model validation."""
    ppo_steps_per_round: int = 50_000
    ppo_chunk_steps: int = 10_240
    """PPO runs in chunks of this many steps; between chunks the reward is refitted if
    ``refit_min_labels`` new labels arrived (0: one chunk, no refits during PPO)."""
    refit_min_labels: int = 10
    refit_epochs: int = 8
    """A refit during PPO continues from the current weights, so it needs few epochs."""
    n_envs: int = 4
    ppo_lr: float = PRODUCT_PPO_LR
    """PPO's learning rate (``trainer.defaults.PRODUCT_PPO_LR``; see docs/trainer.md)."""
    value_warmup_timesteps: int = 20_000
    value_rewarmup_timesteps: int = 2048
    bc_coef: float = 1.0
    bc_decay_timesteps: int = 200_000
    bc_floor: float | None = None
    """The BC term's weight never decays below this share of ``bc_coef`` (None: the env's
    product setting, ``trainer.defaults.ENV_PRODUCT_SETTINGS``: 1 on Humanoid-v5, else 0)."""
    ppo_target_kl: float | None = None
    """Stop a PPO update's epochs once its approximate KL passes 1.5 × this (0: no limit;
    None: the env's product setting, 0.03 on Humanoid-v5, else 0). Fixed when BC makes the
    first policy: it is saved with it."""
    fallen_learned_reward: float | str | None = None
    """PPO's reward, in the learned reward's normalised units, on the steps after the env
    would have ended the episode (the body fell; ``trainer.ppo.PPOConfig.fallen_reward``).
    With no clip after a fall the reward model never sees a lying body, so what it pays
    there is a guess PPO can exploit. None: the env's product setting (−3 on Hopper-v5,
    ``trainer.defaults.ENV_PRODUCT_SETTINGS``); ``"learned"``: the learned reward as it is.
    Fixed when BC makes the first policy: it is saved with it."""
    max_rounds: int = 0
    """Stop after this many PPO rounds (0: keep going)."""
    ppo_lr_anneal: bool | None = None
    """PPO's learning rate falls linearly from ``ppo_lr`` to 0 over ``max_rounds`` ×
    ``ppo_steps_per_round`` steps (``trainer.run.RunConfig.ppo_lr_anneal``). None: the
    env's product setting (``trainer.defaults.ENV_PRODUCT_SETTINGS``). With no
    ``max_rounds`` the run has no end to anneal to, and the rate stays ``ppo_lr``."""
    eval_episodes: int = 5
    width: int = 320
    height: int = 240
    fps: float = 30.0
    poll_seconds: float = 2.0

    @classmethod
    def from_experiment(cls, config: dict[str, Any]) -> "WorkerConfig":
        """The experiment's settings, checked: an unknown name, a value of the wrong type or
        out of range is a ValueError that names it (before any worker runs on it)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - names)
        if unknown:
            raise ValueError(
                f"unknown experiment setting(s) {unknown}; valid ones: {', '.join(sorted(names))}"
            )
        made = cls(**config)
        made.check()
        return made

    @classmethod
    def problem(cls, config: dict[str, Any]) -> str | None:
        """What ``from_experiment`` would refuse in ``config``, in words (None: nothing)."""
        try:
            cls.from_experiment(dict(config))
        except (TypeError, ValueError) as exc:
            return str(exc)
        return None

    def check(self) -> None:
        problems = [p for f in fields(self) if (p := _setting_problem(f.name, getattr(self, f.name), f.type))]
        if not problems and self.min_backlog > self.max_backlog:
            problems.append(f"min_backlog ({self.min_backlog}) is above max_backlog ({self.max_backlog})")
        if problems:
            raise ValueError("bad experiment setting(s): " + "; ".join(problems))


# Each numeric setting's allowed range: (lowest, highest, lowest excluded).
_AT_LEAST_ONE = (1, None, False)
_NOT_NEGATIVE = (0, None, False)
_POSITIVE = (0, None, True)
_SETTING_RANGES: dict[str, tuple[float, float | None, bool]] = {
    **dict.fromkeys(
        ("bc_updates", "bc_batch_size", "segments_per_round", "pairs_per_round", "labels_per_pair",
         "labels_per_round", "min_labels", "max_backlog", "ensemble_size", "reward_epochs",
         "ppo_steps_per_round", "refit_epochs", "n_envs", "eval_episodes"),
        _AT_LEAST_ONE,
    ),
    **dict.fromkeys(
        ("n_demo_segments", "first_round_labels", "min_backlog", "val_every", "ppo_chunk_steps", "refit_min_labels",
         "value_warmup_timesteps", "value_rewarmup_timesteps", "bc_coef", "bc_decay_timesteps",
         "ppo_target_kl", "max_rounds", "seed"),
        _NOT_NEGATIVE,
    ),
    **dict.fromkeys(("segment_seconds", "label_timeout_s", "ppo_lr", "fps", "poll_seconds"), _POSITIVE),
    "demo_segment_len": (2, None, False),
    "candidates_factor": _AT_LEAST_ONE,
    "bc_floor": (0, 1, False),
    "width": (16, 4096, False),
    "height": (16, 4096, False),
}  # fmt: skip
_CHOICES = {"query_strategy": ("disagreement", "uniform"), "fallen_learned_reward": (LEARNED,)}


def _setting_problem(name: str, value: Any, annotation: Any) -> str | None:
    """What is wrong with one setting's value (None: nothing). The annotations are strings
    (``from __future__ import annotations``): "int", "float | None", "bool", "str"…"""
    kinds = str(annotation).replace(" ", "").split("|")
    if value is None:
        return None if "None" in kinds else f"{name} may not be null"
    if "bool" in kinds:
        return None if isinstance(value, bool) else f"{name} must be true or false, not {value!r}"
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    if "str" in kinds:
        choices = _CHOICES.get(name)
        if "float" in kinds:  # a number or a word (fallen_learned_reward)
            wanted = "a number or " + " or ".join(map(repr, choices or ()))
        else:
            wanted = f"one of {', '.join(choices)}" if choices else "a string"
        if isinstance(value, str):
            return None if choices is None or value in choices else f"{name} must be {wanted}, not {value!r}"
        if "float" not in kinds or not numeric:
            return f"{name} must be {wanted}, not {value!r}"
    if "int" in kinds and not (numeric and isinstance(value, int)):
        return f"{name} must be a whole number, not {value!r}"
    if "float" in kinds and not (numeric and math.isfinite(value)):
        return f"{name} must be a number, not {value!r}"
    low, high, open_low = _SETTING_RANGES.get(name, (None, None, False))
    if low is not None and (value <= low if open_low else value < low):
        return f"{name} must be {'above' if open_low else 'at least'} {low}, not {value!r}"
    if high is not None and value > high:
        return f"{name} must be at most {high}, not {value!r}"
    return None


def atomic_write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(data, indent=2).encode())  # a full disk leaves no partial file


def atomic_dir(final: Path, build: Callable[[Path], None]) -> Path:
    """Build a directory under a temporary name, then rename it into place."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    try:
        build(tmp)
        if final.exists():  # a previous attempt finished after all: keep the complete one
            shutil.rmtree(tmp)
        else:
            tmp.rename(final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


class ExperimentWorker:
    """Runs the trainer loop of one experiment; ``run()`` until stopped or max_rounds."""

    def __init__(
        self,
        db: Database,
        experiment_id: int,
        *,
        data_dir: Path | None = None,
        worker_id: str | None = None,
        lease_seconds: float = 60.0,
        heartbeat_seconds: float = 5.0,
    ) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.data_dir = Path(data_dir or db.settings.data_dir).resolve()
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.lease_seconds = lease_seconds
        self.heartbeat_seconds = heartbeat_seconds
        with db.read_session() as s:
            exp = s.get(Experiment, experiment_id)
            if exp is None:
                raise ValueError(f"no experiment with id {experiment_id}; see `preflab experiment list`")
            self.env_id = exp.env_id
            self.name = exp.name
            self.config = WorkerConfig.from_experiment(dict(exp.config or {}))
        self.root = experiment_dir(self.data_dir, experiment_id)
        self.state_path = self.root / "state.json"
        self.stop_event = threading.Event()
        self.lost_lease = threading.Event()
        self._phase = "starting"
        self._progress: Callable[[], float | None] = lambda: None
        self._hb_thread: threading.Thread | None = None
        self._renderer: Any = None
        self._pairs_lock = threading.Lock()
        self.timings: dict[tuple[int, str], float] = {}
        self.latencies: dict[int, list[float]] = {}
        self.refits: dict[int, int] = {}

    def setting(self, name: str, fallback: float) -> float:
        """A ``WorkerConfig`` setting left at None: the env's product value, else ``fallback``."""
        return product_setting(self.env_id, name, getattr(self.config, name), fallback)

    # ------------------------------------------------------------------ paths
    def policy_dir(self, r: int) -> Path:
        return round_policy_dir(self.root, r)

    def reward_dir(self, r: int) -> Path:
        return self.root / "reward" / f"round_{r:03d}"

    def segments_dir(self, r: int) -> Path:
        return self.root / "segments" / f"round_{r:03d}"

    def clip_rel(self, r: int, i: int) -> str:
        return f"clips/{self.experiment_id}/r{r:03d}_{i:03d}.mp4"

    # ------------------------------------------------------------------ state
    def load_state(self) -> dict[str, Any]:
        if self.state_path.exists():
            return json.loads(self.state_path.read_text())
        return {"round": 0, "stage": "bc", "label_cursor": 0, "fit_upto": None, "wait_started": None}

    def save_state(self, state: dict[str, Any]) -> None:
        atomic_write_json(self.state_path, state)

    # ------------------------------------------------------------------ lease + heartbeat
    def acquire(self) -> None:
        """Take the experiment's lease, or raise WorkerLockedError if a live worker holds it."""
        import datetime as dt

        for _ in range(3):
            try:
                with self.db.session() as s:
                    now = utcnow()
                    row = s.execute(
                        select(WorkerState).where(WorkerState.experiment_id == self.experiment_id).with_for_update()
                    ).scalar_one_or_none()
                    if row is None:
                        row = WorkerState(experiment_id=self.experiment_id)
                        s.add(row)
                    elif row.worker_id and row.worker_id != self.worker_id and row.lease_until and row.lease_until > now:
                        raise WorkerLockedError(
                            f"experiment {self.name!r} is being trained by worker {row.worker_id} "
                            f"(heartbeat {row.heartbeat_at:%H:%M:%S} UTC); stop it first or wait "
                            f"{(row.lease_until - now).total_seconds():.0f} s for its lease to expire"
                        )
                    row.worker_id = self.worker_id
                    row.lease_until = now + dt.timedelta(seconds=self.lease_seconds)
                    row.heartbeat_at = now
                    row.phase = "starting"
                    row.progress = None
                return
            except IntegrityError:  # two workers inserted the row at once: look again
                continue
        raise WorkerLockedError(f"could not take the lease of experiment {self.name!r}")

    def heartbeat(self) -> None:
        """Renew the lease and publish the phase; flags ``lost_lease`` if someone took it."""
        import datetime as dt

        now = utcnow()
        try:
            progress = self._progress()
        except Exception:
            progress = None
        with self.db.session() as s:
            res = s.execute(
                update(WorkerState)
                .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                .values(
                    heartbeat_at=now,
                    lease_until=now + dt.timedelta(seconds=self.lease_seconds),
                    phase=self._phase[:200],
                    progress=progress,
                )
            )
            if res.rowcount == 0:
                self.lost_lease.set()

    def release(self) -> None:
        with self.db.session() as s:
            s.execute(
                update(WorkerState)
                .where(WorkerState.experiment_id == self.experiment_id, WorkerState.worker_id == self.worker_id)
                .values(
                    worker_id=None,
                    lease_until=None,
                    phase=self._phase if self._phase.startswith("finished") else f"stopped ({self._phase})"[:200],
                    progress=None,
                    heartbeat_at=utcnow(),
                )
            )

    def set_phase(self, phase: str, progress: Callable[[], float | None] | None = None) -> None:
        if phase != self._phase:
            log.info("[%s] %s", self.name, phase)
        self._phase = phase
        self._progress = progress or (lambda: None)
        self._beat_safely()

    def _beat_safely(self) -> None:
        try:
            self.heartbeat()
        except Exception as exc:  # a briefly unreachable database must not kill training
            log.warning("heartbeat failed (%s); retrying", exc)

    def _heartbeat_loop(self) -> None:
        while not self.stop_event.wait(self.heartbeat_seconds):
            self._beat_safely()
            if self.lost_lease.is_set():
                return
            try:
                self.top_up()
            except Exception as exc:
                log.warning("queue top-up failed: %s", exc)

    @contextmanager
    def timed(self, round_index: int, name: str) -> Iterator[None]:
        """Record this block's wall time as the round's ``seconds_<name>`` metric (summed)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            key = (round_index, name)
            self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0
            try:
                self.put_metrics(round_index, {f"seconds_{name}": self.timings[key]})
            except Exception as exc:  # timing is best effort; never fail a stage over it
                log.warning("could not record timing %s: %s", name, exc)

    def check_lease(self) -> None:
        if self.lost_lease.is_set():
            raise LostLeaseError(f"worker {self.worker_id} lost the lease of experiment {self.name!r}")

    # ------------------------------------------------------------------ database helpers
    def put_metrics(self, round_index: int | None, values: dict[str, float | None], step: int | None = None) -> None:
        """Replace this round's metrics of these names (idempotent on re-run)."""
        clean = {k: float(v) for k, v in values.items() if v is not None and np.isfinite(v)}
        if not clean:
            return
        with self.db.session() as s:
            cond = Metric.round_index.is_(None) if round_index is None else Metric.round_index == round_index
            s.execute(
                delete(Metric).where(Metric.experiment_id == self.experiment_id, cond, Metric.name.in_(list(clean)))
            )
            s.add_all(
                Metric(experiment_id=self.experiment_id, round_index=round_index, step=step, name=k, value=v)
                for k, v in clean.items()
            )

    def round_row(self, r: int, checkpoint: Path | None = None, status: str | None = None) -> int:
        with self.db.session() as s:
            row = s.scalar(select(Round).where(Round.experiment_id == self.experiment_id, Round.index == r))
            if row is None:
                row = Round(experiment_id=self.experiment_id, index=r)
                s.add(row)
            if checkpoint is not None:
                row.checkpoint_path = str(checkpoint.relative_to(self.data_dir))
            if status is not None:
                row.status = status
                if status == "done":
                    row.finished_at = utcnow()
            s.flush()
            return row.id

    def open_pairs(self, s: Any) -> int:
        """Pairs still wanting labels that nobody has skipped: the queue the backlog bounds
        and the top-up refills. A skipped pair stays open for other labellers but is not
        counted, or a lone labeller who skips would be left with nothing new to label."""
        return int(
            s.scalar(
                select(func.count())
                .select_from(Comparison)
                .where(
                    Comparison.experiment_id == self.experiment_id,
                    Comparison.labels_done < Comparison.labels_wanted,
                    ~exists().where(Label.comparison_id == Comparison.id, Label.choice == SKIP),
                )
            )
            or 0
        )

    def usable_labels_after(self, cursor: int) -> tuple[int, int]:
        """(count of usable labels with id > cursor, max label id) for this experiment."""
        with self.db.read_session() as s:
            n = s.scalar(
                select(func.count())
                .select_from(Label)
                .where(Label.experiment_id == self.experiment_id, Label.id > cursor, Label.choice.in_(USABLE))
            )
            top = s.scalar(select(func.max(Label.id)).where(Label.experiment_id == self.experiment_id))
        return int(n or 0), int(top or 0)

    def insert_comparisons(self, round_id: int, pairs: list[tuple[int, int, float]]) -> int:
        """Insert (clip_a, clip_b, priority) pairs not already present; returns how many were new."""
        if not pairs:
            return 0
        cfg = self.config
        ids = sorted({p[0] for p in pairs} | {p[1] for p in pairs})
        with self.db.session() as s:
            existing = {
                tuple(row)
                for row in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(
                        Comparison.experiment_id == self.experiment_id,
                        Comparison.clip_a_id.in_(ids),
                        Comparison.clip_b_id.in_(ids),
                    )
                )
            }
            new = [
                Comparison(
                    experiment_id=self.experiment_id,
                    clip_a_id=a,
                    clip_b_id=b,
                    round_id=round_id,
                    priority=float(priority),
                    labels_wanted=cfg.labels_per_pair,
                )
                for a, b, priority in pairs
                if (a, b) not in existing and (b, a) not in existing
            ]
            s.add_all(new)
        return len(new)

    # ------------------------------------------------------------------ stages
    def stage_bc(self, state: dict[str, Any]) -> None:
        from trainer.bc import BCConfig, clone
        from trainer.demos import bundled_demos_path, slice_demos
        from trainer.ppo import PPOConfig
        from trainer.run import evaluate_bundle
        from trainer.types import Demos

        cfg = self.config
        out = self.policy_dir(0)
        demos_path = Path(cfg.demos) if cfg.demos else bundled_demos_path(self.env_id)
        demos = Demos.load(demos_path)
        if not out.exists():
            self.set_phase("behavioural cloning from demos")
            bc_demos = demos
            if cfg.n_demo_segments > 0:
                bc_demos = slice_demos(demos, cfg.n_demo_segments, cfg.demo_segment_len, seed=cfg.seed)

            def build(tmp: Path) -> None:
                bundle, _ = clone(
                    bc_demos,
                    self.env_id,
                    tmp,
                    seed=cfg.seed,
                    config=BCConfig(n_updates=cfg.bc_updates, batch_size=cfg.bc_batch_size, log_std_scaled=cfg.bc_std_scaled),
                    ppo_config=PPOConfig(
                        n_envs=cfg.n_envs,
                        learning_rate=cfg.ppo_lr,
                        target_kl=self.setting("ppo_target_kl", 0.0) or None,
                        fallen_reward=fallen_reward_setting(self.env_id, cfg.fallen_learned_reward),
                    ),
                )
                bc_demos.save(tmp / "bc_demos.npz")
                bundle.close()

            import torch

            # Nothing else runs yet: BC may use every core.
            torch.set_num_threads(os.cpu_count() or 1)
            try:
                with self.timed(0, "bc"):
                    atomic_dir(out, build)
            finally:
                torch.set_num_threads(1)
        self.set_phase("evaluating the BC policy")
        from trainer.ppo import load_bundle

        bundle = load_bundle(out, self.env_id, seed=cfg.seed)
        mean, std = evaluate_bundle(bundle, self.env_id, cfg.eval_episodes, seed=10_000)
        bundle.close()
        self.put_metrics(None, {"bc_return": mean, "expert_return": demos.expert_return()})
        self.put_metrics(0, {"true_return_mean": mean, "true_return_std": std, "env_steps": 0})
        self.round_row(0, checkpoint=out)
        state.update(stage="publish", round=0)

    def _renderer_for(self) -> Any:
        if self._renderer is None:
            from trainer.render import Renderer

            self._renderer = Renderer(self.env_id, width=self.config.width, height=self.config.height)
        return self._renderer

    def stage_publish(self, state: dict[str, Any]) -> None:
        cfg = self.config
        r = int(state["round"])
        seg_dir = self.segments_dir(r)
        if not seg_dir.exists():
            self.set_phase(f"round {r}: rolling out policy {r}")
            with self.timed(r, "rollout"):
                segs = self._rollout(r)

            def build(tmp: Path) -> None:
                tmp.mkdir(parents=True)
                for i, seg in enumerate(segs):
                    seg.save(tmp / f"r{r:03d}_{i:03d}.npz")

            atomic_dir(seg_dir, build)
        files = sorted(seg_dir.glob("*.npz"))
        segments = self.round_segments(r)
        renderer = self._renderer_for()
        done = [0]
        self.set_phase(f"round {r}: rendering {len(files)} clips", lambda: done[0] / max(1, len(files)))
        with self.timed(r, "render"):
            for i, seg in enumerate(segments):
                out = self.data_dir / self.clip_rel(r, i)
                if not out.exists():
                    out.parent.mkdir(parents=True, exist_ok=True)
                    renderer.render_segment(seg, out, fps=cfg.fps)
                done[0] = i + 1
                self.check_lease()
        with self.timed(r, "database"):
            round_id = self.round_row(r, checkpoint=self.policy_dir(r))
            clip_ids = self.insert_clips(r, round_id, files, segments)
        with self.timed(r, "query_selection"):
            self.publish_pairs(r, round_id, clip_ids, segments, cfg.pairs_per_round)
        state.update(stage="wait", label_cursor=state.get("label_cursor", 0), wait_started=time.time())

    def _rollout(self, r: int) -> list[Segment]:
        from trainer.envs import segment_steps
        from trainer.ppo import load_bundle
        from trainer.rollout import collect_segments

        cfg = self.config
        bundle = load_bundle(self.policy_dir(r), self.env_id, seed=cfg.seed + r)
        try:
            return collect_segments(
                bundle.model,
                self.env_id,
                cfg.segments_per_round,
                seed=int(np.random.default_rng([cfg.seed, r, 7]).integers(2**31 - 1)),
                obs_normalizer=bundle.vecnorm,
                deterministic=False,
                seg_len=segment_steps(self.env_id, cfg.segment_seconds),
                horizon=bundle.config.horizon,
                meta={"round": r, "checkpoint": f"round_{r:03d}"},
                skip_fallen=cfg.skip_fallen_windows,
            )
        finally:
            bundle.close()

    def insert_clips(self, r: int, round_id: int, files: list[Path], segments: list[Segment]) -> list[int]:
        keys = [f"r{r:03d}_{i:03d}" for i in range(len(files))]
        with self.db.session() as s:
            have = dict(
                s.execute(
                    select(Clip.key, Clip.id).where(Clip.experiment_id == self.experiment_id, Clip.key.in_(keys))
                ).all()
            )
            for i, (path, seg) in enumerate(zip(files, segments)):
                if keys[i] in have:
                    continue
                clip = Clip(
                    experiment_id=self.experiment_id,
                    round_id=round_id,
                    key=keys[i],
                    video_path=self.clip_rel(r, i),
                    segment_path=str(path.relative_to(self.data_dir)),
                    n_steps=seg.n_steps,
                    fps=self.config.fps,
                    true_return=seg.true_return,
                    info={"round": r, "checkpoint": f"round_{r:03d}", "start": seg.meta.get("start")},
                )
                s.add(clip)
                s.flush()
                have[keys[i]] = clip.id
        return [have[k] for k in keys]

    def publish_pairs(
        self, r: int, round_id: int, clip_ids: list[int], segments: list[Segment], n_pairs: int
    ) -> int:
        """Choose up to ``n_pairs`` new pairs among this round's clips and insert them."""
        with self._pairs_lock:  # the heartbeat thread tops up too
            return self._publish_pairs(r, round_id, clip_ids, segments, n_pairs)

    def _publish_pairs(
        self, r: int, round_id: int, clip_ids: list[int], segments: list[Segment], n_pairs: int
    ) -> int:
        # The new pairs are committed before the stale ones are retired, in a separate
        # transaction: retiring first left labellers with "nothing to label" until the
        # insert landed (8-61 of ~1,450 asks around round changes on PostgreSQL, found by
        # benchmarks/bench_load.py). Between the two commits both rounds' pairs are open,
        # newest first by priority, so the backlog may briefly exceed ``max_backlog`` by
        # the pairs about to be retired; the room is planned as if they were gone already.
        # A worker killed between the commits inserts no pair twice when it publishes
        # again (this round's pairs are excluded, and inserts skip existing clip pairs),
        # and the retirement it then does deletes only pairs nobody has touched.
        from trainer.reward_model import RewardModel, pair_disagreement, select_pairs

        cfg = self.config
        with self.db.read_session() as s:
            # Open first, then retirable: a label or claim landing in between only shrinks the room.
            open_now = self.open_pairs(s)
            retirable = int(s.scalar(select(func.count()).select_from(Comparison).where(*self._stale(round_id))) or 0)
            room = cfg.max_backlog - (open_now - retirable)
            index = {cid: i for i, cid in enumerate(clip_ids)}
            taken = {
                (index[a], index[b])
                for a, b in s.execute(
                    select(Comparison.clip_a_id, Comparison.clip_b_id).where(Comparison.round_id == round_id)
                )
                if a in index and b in index
            }
        n = min(n_pairs, room)
        added = 0
        if n > 0:
            model = None
            if r > 0 and (self.reward_dir(r - 1) / "reward_model.json").exists():
                model = RewardModel.load(self.reward_dir(r - 1))
            rng = np.random.default_rng([cfg.seed, r, len(taken)])
            strategy = cfg.query_strategy if model is not None else "uniform"
            pairs = select_pairs(
                model, segments, n, rng=rng, candidates_factor=cfg.candidates_factor, strategy=strategy, exclude=taken
            )
            prio = pair_disagreement(model, segments, pairs) if model is not None else np.zeros(len(pairs))
            # Newer rounds first; within a round, most-disagreed first.
            rows = [(clip_ids[i], clip_ids[j], r * 10.0 + float(p)) for (i, j), p in zip(pairs, prio)]
            added = self.insert_comparisons(round_id, rows)
        if retirable:  # else nothing is stale, and nothing can push the backlog past its bound
            self.retire_stale_pairs(round_id, trim=added)
        return added

    def _unstarted(self) -> tuple[Any, ...]:
        """Pairs nobody has touched (no lease, no label, not gold): safe to delete."""
        return (
            Comparison.experiment_id == self.experiment_id,
            Comparison.is_gold == False,  # noqa: E712  (gold pairs stay until labelled)
            Comparison.labels_done == 0,
            ~exists().where(Assignment.comparison_id == Comparison.id),
            ~exists().where(Label.comparison_id == Comparison.id),
        )

    def _stale(self, round_id: int) -> tuple[Any, ...]:
        """Unstarted pairs of rounds other than ``round_id``: a stale policy's, to retire."""
        return (*self._unstarted(), Comparison.round_id != round_id)

    def _delete_unclaimed(self, s: Any, where: tuple[Any, ...], limit: int | None = None, order: Any = ()) -> int:
        """Delete the pairs matching ``where`` that no labeller is claiming; returns how many.

        On PostgreSQL a labeller may be claiming one of these pairs right now (its row
        locked, its assignment not yet committed): a plain DELETE waited for that lock,
        deleted the pair anyway, and the cascade took the new assignment with it (the
        labeller's answer then got a 404; found by benchmarks/bench_load.py). So lock the
        pairs nobody is claiming (SKIP LOCKED, as app/assignment.py claims), then delete
        them with the conditions re-checked in a new statement, which sees every claim
        committed before our locks. SQLite holds the write lock already."""
        query = select(Comparison.id).where(*where).order_by(*order)
        if limit is not None:
            query = query.limit(limit)
        ids = s.scalars(query.with_for_update(skip_locked=True)).all()
        if not ids:
            return 0
        return int(s.execute(delete(Comparison).where(Comparison.id.in_(ids), *where)).rowcount or 0)

    def retire_stale_pairs(self, round_id: int, trim: int = 0) -> int:
        """Delete earlier rounds' unstarted pairs (called after this round's pairs are in).

        A stale pair a labeller claimed after the publish planned its room survives (a
        claimed pair is never deleted) and would push the backlog past ``max_backlog``;
        up to ``trim`` of this round's unstarted pairs, the lowest-priority ones, then go
        instead, so the bound holds once the stale pairs are gone. ``trim`` is the number
        just inserted: only they can have caused the excess. Returns the pairs retired."""
        with self.db.session() as s:
            retired = self._delete_unclaimed(s, self._stale(round_id))
            excess = min(trim, self.open_pairs(s) - self.config.max_backlog)
            if excess > 0:
                fresh = (*self._unstarted(), Comparison.round_id == round_id)
                order = (Comparison.priority.asc(), Comparison.id.desc())
                dropped = self._delete_unclaimed(s, fresh, limit=excess, order=order)
                log.info("[%s] stale pairs claimed during the publish; dropped %d new pairs to keep the backlog bound",
                         self.name, dropped)
        return retired

    def top_up(self) -> int:
        """Keep labellers busy while the worker trains: add pairs from the newest clips."""
        state = self.load_state()
        r = int(state.get("round", 0))
        seg_dir = self.segments_dir(r)
        if state.get("stage") in ("bc", "publish") or not seg_dir.exists():
            return 0
        with self.db.read_session() as s:
            if self.open_pairs(s) >= self.config.min_backlog:
                return 0
            round_id = s.scalar(select(Round.id).where(Round.experiment_id == self.experiment_id, Round.index == r))
            clips = s.execute(
                select(Clip.id, Clip.segment_path)
                .where(Clip.experiment_id == self.experiment_id, Clip.round_id == round_id)
                .order_by(Clip.key)
            ).all()
        if round_id is None or len(clips) < 2:
            return 0
        segments = [Segment.load(self.data_dir / p) for _, p in clips]
        added = self.publish_pairs(r, round_id, [c for c, _ in clips], segments, self.config.min_backlog)
        if added:
            log.info("[%s] topped the queue up with %d pairs", self.name, added)
        return added

    def stage_wait(self, state: dict[str, Any]) -> bool:
        """True when enough new labels arrived (the fit cursor is then frozen in state)."""
        cfg = self.config
        cursor = int(state.get("label_cursor", 0))
        n_new, top = self.usable_labels_after(cursor)
        waited = time.time() - float(state.get("wait_started") or time.time())
        r = int(state["round"])
        # Round 0's clips are the cloned policy's: its labels fit the reward PPO first follows.
        if r == 0:
            clips = len(list(self.segments_dir(r).glob("*.npz")))
            pairs = clips * (clips - 1) // 2 * cfg.labels_per_pair
            need = first_round_labels_setting(self.env_id, cfg.first_round_labels, cfg.labels_per_round, most=pairs)
        else:
            need = cfg.labels_per_round
        self.set_phase(
            f"round {r}: waiting for labels ({n_new}/{need})",
            lambda: min(1.0, n_new / max(1, need)),
        )
        if n_new >= need or (waited >= cfg.label_timeout_s and n_new >= cfg.min_labels):
            self.put_metrics(r, {"seconds_wait": waited})
            state.update(stage="fit", fit_upto=top)
            return True
        return False

    def load_preferences(self, upto: int) -> tuple[list[Segment], list[tuple[int, int, float]], list[bool], int]:
        """Every usable label with id ≤ upto → (segments, prefs over their indices, val mask, n labels)."""
        cfg = self.config
        with self.db.read_session() as s:
            rows = s.execute(
                select(Label.id, Label.left_clip_id, Label.right_clip_id, Label.choice)
                .where(Label.experiment_id == self.experiment_id, Label.id <= upto, Label.choice.in_(USABLE))
                .order_by(Label.id)
            ).all()
            clip_ids = {c for row in rows for c in (row[1], row[2])}
            paths = dict(s.execute(select(Clip.id, Clip.segment_path).where(Clip.id.in_(clip_ids))).all())
        index: dict[int, int] = {}
        segments: list[Segment] = []
        prefs: list[tuple[int, int, float]] = []
        val: list[bool] = []
        for label_id, left, right, choice in rows:
            for cid in (left, right):
                if cid not in index:
                    if not paths.get(cid):
                        break
                    index[cid] = len(segments)
                    segments.append(Segment.load(self.data_dir / paths[cid]))
            if left not in index or right not in index:
                continue  # a clip without a segment file (inserted by hand): cannot train on it
            target = preference_target(choice, index[left], index[right])
            if target is not None:
                prefs.append(target)
                val.append(cfg.val_every > 0 and label_id % cfg.val_every == 0)
        return segments, prefs, val, len(rows)

    def round_segments(self, r: int) -> list[Segment]:
        """Round r's segments, in clip-key order."""
        return [Segment.load(p) for p in sorted(self.segments_dir(r).glob("*.npz"))]

    def fit_on_labels(
        self, r: int, model: Any, upto: int, *, epochs: int, rng_key: int
    ) -> tuple[Any, Any, list[Segment], int, int]:
        """Fit (or refit) the reward on every usable label with id ≤ upto, renormalised on
        round r's segments. Returns (model, report, round segments, n labels, n prefs)."""
        from trainer.run import fit_reward

        cfg = self.config
        segments, prefs, val, n_labels = self.load_preferences(upto)
        if not prefs:
            raise RuntimeError("no usable labels to fit on; this should not happen after the wait stage")
        recent = self.round_segments(r)
        model, report = fit_reward(
            model,
            segments,
            prefs,
            rng=np.random.default_rng([cfg.seed, r, rng_key]),
            val_mask=val if any(val) and not all(val) else None,
            recent_segments=recent,
            ensemble_size=cfg.ensemble_size,
            epochs=epochs,
            round_index=r,
            seed=cfg.seed,
        )
        return model, report, recent, n_labels, len(prefs)

    def stage_fit(self, state: dict[str, Any]) -> None:
        from trainer.reward_model import RewardModel, return_correlation

        cfg = self.config
        r = int(state["round"])
        upto = int(state["fit_upto"])
        out = self.reward_dir(r)
        if not out.exists():
            self.set_phase(f"round {r}: fitting the reward model")
            prev = RewardModel.load(self.reward_dir(r - 1)) if r > 0 and self.reward_dir(r - 1).exists() else None
            t0 = time.perf_counter()
            model, report, recent, n_labels, n_prefs = self.fit_on_labels(
                r, prev, upto, epochs=cfg.reward_epochs, rng_key=11
            )

            def build(tmp: Path) -> None:
                model.save(tmp)
                atomic_write_json(
                    tmp / "fit.json",
                    {"labels_upto": upto, "n_labels": n_labels, "n_prefs": n_prefs, "val_acc": report.val_acc},
                )

            atomic_dir(out, build)
            fit_seconds = time.perf_counter() - t0
            self._record_latency(r, int(state.get("label_cursor", 0)), upto)
            self.put_metrics(
                r,
                {
                    "seconds_fit": fit_seconds,
                    "reward_val_acc": report.val_acc,
                    "reward_val_loss": report.val_loss,
                    "reward_train_loss": report.train_loss,
                    "return_corr": return_correlation(model, recent),
                    "labels_total": float(n_labels),
                    "usable_labels": float(n_prefs),
                },
            )
        self.pick_policy(r, reward_round=r)
        state.update(stage="ppo", label_cursor=upto)

    def pick_episodes(self, r: int) -> list[Segment]:
        """Policy r's ``PICK_EPISODES`` deterministic episodes on the training env, each as
        long as the true env's (falls included, marked ``fell_at``): rolled once, kept
        under ``pick_episodes/round_NNN``, and scored again by every newer reward model."""
        from trainer.ppo import load_bundle
        from trainer.run import pick_episode_steps, whole_episodes

        final = self.root / "pick_episodes" / f"round_{r:03d}"
        if not final.exists():
            self.set_phase(f"rolling out policy {r} for the pick ({PICK_EPISODES} whole episodes)")

            def build(tmp: Path) -> None:
                bundle = load_bundle(self.policy_dir(r), self.env_id, seed=self.config.seed)
                try:
                    steps = pick_episode_steps(self.env_id, bundle.config.horizon)
                    episodes = whole_episodes(bundle, self.env_id, PICK_EPISODES, seed=PICK_SEED + r, steps=steps)
                finally:
                    bundle.close()
                for k, episode in enumerate(episodes):
                    episode.save(tmp / f"episode_{k}.npz")

            atomic_dir(final, build)
        return [Segment.load(p) for p in sorted(final.glob("episode_*.npz"))]

    def _ppo_fallen_reward(self, r: int) -> float | None:
        """The fallen reward PPO trained policy r with: saved with the policy (fixed when BC
        made the first one), else the experiment's setting."""
        from trainer.ppo import saved_ppo_config

        saved = saved_ppo_config(self.policy_dir(r))
        if saved is not None:
            return saved.fallen_reward
        return fallen_reward_setting(self.env_id, self.config.fallen_learned_reward)

    def pick_policy(self, upto: int, *, reward_round: int) -> dict[str, Any]:
        """Score policies 0..upto with round ``reward_round``'s reward model and record the
        one it prefers in ``best_policy.json`` (and the ``learned_score`` / ``best_round``
        metrics).

        PPO on a learned reward can walk off after reaching expert level, so the last
        policy is not always the one to ship, and the true reward is not available to
        choose with. Each policy plays the same ``PICK_EPISODES`` deterministic episodes,
        as long as the true env's (``pick_episodes``: rolled once per policy), and scores
        its mean return under the reward PPO trains on: the model's normalised reward,
        and the experiment's fallen reward from the step the true env would have ended the
        episode on. The mean predicted return of each round's own clips is kept beside it
        (``segment_scores``, the pick before 2026-12-18); it was biased towards policies
        that fall, since no clip starts after a fall and the deterministic policy that is
        shipped is not the sampled one the clips show. The file is rewritten whole each
        time; a crash before it is written just redoes the scoring on restart.
        """
        from trainer.reward_model import RewardModel
        from trainer.run import ppo_reward_returns

        self.set_phase(f"round {reward_round}: scoring policies 0..{upto} by the learned reward")
        model = RewardModel.load(self.reward_dir(reward_round))
        fallen = self._ppo_fallen_reward(upto)
        scores: list[float] = []
        falls: list[int] = []
        segment_scores: list[float | None] = []
        for i in range(upto + 1):
            episodes = self.pick_episodes(i)
            scores.append(float(np.mean(ppo_reward_returns(model, episodes, fallen_reward=fallen))))
            falls.append(sum("fell_at" in e.meta for e in episodes))
            segments = self.round_segments(i)
            segment_scores.append(float(np.mean(model.predicted_returns(segments))) if segments else None)
        best = int(np.argmax(scores))
        result = {
            "round": best,
            "scores": scores,
            "reward_model_round": reward_round,
            "method": PICK_METHOD,
            "episodes_per_policy": PICK_EPISODES,
            "episode_steps": int(episodes[0].n_steps),
            "falls_per_policy": falls,
            "fallen_reward": fallen,
            "segment_scores": segment_scores,
            "experiment_id": self.experiment_id,
            "env_id": self.env_id,
        }
        atomic_write_json(self.root / BEST_POLICY_FILE, result)
        for i, score in enumerate(scores):
            self.put_metrics(i, {"learned_score": score})
        self.put_metrics(None, {"best_round": float(best)})
        log.info(
            "[%s] the round-%d reward model prefers policy %d (%s)",
            self.name, reward_round, best, ", ".join(f"{v:.2f}" for v in scores),
        )  # fmt: skip
        return result

    def _pick_at_finish(self, r: int) -> None:
        """The last policy (round r) is published but never followed by a fit: score it
        with the newest reward model, so a finished run's pick covers every policy."""
        if r < 1 or not self.reward_dir(r - 1).exists():
            return
        path = self.root / BEST_POLICY_FILE
        if path.exists():
            try:
                done = json.loads(path.read_text())
                if (
                    len(done.get("scores", [])) == r + 1
                    and done.get("reward_model_round") == r - 1
                    and done.get("method") == PICK_METHOD
                ):
                    return
            except (OSError, ValueError):
                pass  # unreadable: write it again
        self.pick_policy(r, reward_round=r - 1)

    def _refit_during_ppo(self, r: int, reward: Any, cursor: int) -> int:
        """Between PPO chunks: if enough labels landed, refit the reward PPO is using.

        Labellers see their answers matter within a chunk instead of a whole round. The
        refit is not checkpointed: a restarted round retrains from the stage's reward
        model, and the next fit uses every label anyway. Returns the new label cursor.
        """
        cfg = self.config
        n_new, top = self.usable_labels_after(cursor)
        if cfg.refit_min_labels <= 0 or n_new < cfg.refit_min_labels:
            return cursor
        from trainer.reward_model import return_correlation

        phase = self._phase
        self.set_phase(f"PPO round {r + 1}: refitting the reward on {n_new} new labels")
        t0 = time.perf_counter()
        _, _, recent, n_labels, _ = self.fit_on_labels(r, reward, top, epochs=cfg.refit_epochs, rng_key=top)
        self._record_latency(r, cursor, top)
        self.refits[r] = self.refits.get(r, 0) + 1
        self.put_metrics(
            r,
            {
                "refits_during_ppo": float(self.refits[r]),
                "seconds_refit": time.perf_counter() - t0,
                "return_corr_latest": return_correlation(reward, recent),
                "labels_total": float(n_labels),
            },
        )
        self._phase = phase
        return top

    def _record_latency(self, r: int, cursor: int, upto: int) -> None:
        """Seconds from each label in (cursor, upto] landing to a reward model trained on it."""
        with self.db.read_session() as s:
            landed = s.scalars(
                select(Label.created_at).where(
                    Label.experiment_id == self.experiment_id, Label.id > cursor, Label.id <= upto
                )
            ).all()
        now = utcnow()
        waits = self.latencies.setdefault(r, [])
        waits.extend((now - t).total_seconds() for t in landed)
        if waits:
            self.put_metrics(
                r,
                {
                    "label_to_model_mean_s": float(np.mean(waits)),
                    "label_to_model_p90_s": float(np.percentile(waits, 90)),
                    "label_to_model_max_s": float(np.max(waits)),
                },
            )

    def stage_ppo(self, state: dict[str, Any]) -> None:
        from trainer.ppo import finetune, load_bundle
        from trainer.reward_model import RewardModel
        from trainer.run import evaluate_bundle
        from trainer.types import Demos

        cfg = self.config
        r = int(state["round"])
        out = self.policy_dir(r + 1)
        if not out.exists():
            reward = RewardModel.load(self.reward_dir(r))
            bundle = load_bundle(self.policy_dir(r), self.env_id, seed=cfg.seed + r + 1)
            start = int(bundle.model.num_timesteps)
            steps = cfg.ppo_steps_per_round
            self.set_phase(
                f"PPO round {r + 1}", lambda: min(1.0, (bundle.model.num_timesteps - start) / max(1, steps))
            )
            bc_path = self.policy_dir(0) / "bc_demos.npz"
            bc = Demos.load(bc_path) if bc_path.exists() and cfg.bc_coef > 0 else None
            per_update = bundle.config.n_steps * bundle.config.n_envs
            chunk = max(per_update, (cfg.ppo_chunk_steps // per_update) * per_update) if cfg.ppo_chunk_steps else steps
            if cfg.max_rounds and lr_anneal_setting(self.env_id, cfg.ppo_lr_anneal):
                from trainer.run import anneal_learning_rate

                anneal_learning_rate(bundle.model, cfg.ppo_lr, cfg.max_rounds * steps)
            cursor = int(state.get("label_cursor", 0))
            t0 = time.perf_counter()
            ppo_seconds = 0.0
            first = True
            while bundle.model.num_timesteps - start < steps:
                n = min(chunk, steps - (bundle.model.num_timesteps - start))
                t_chunk = time.perf_counter()
                finetune(
                    bundle,
                    reward,
                    self.env_id,
                    n,
                    seed=cfg.seed + r + 1,
                    # The critic warms up once per round, not once per chunk.
                    value_warmup_timesteps=(
                        (cfg.value_warmup_timesteps if r == 0 else cfg.value_rewarmup_timesteps) if first else 0
                    ),
                    bc_obs=None if bc is None else bc.obs,
                    bc_actions=None if bc is None else bc.actions,
                    bc_coef=cfg.bc_coef if bc is not None else 0.0,
                    bc_decay_timesteps=cfg.bc_decay_timesteps,
                    bc_floor=self.setting("bc_floor", 0.0),
                )
                ppo_seconds += time.perf_counter() - t_chunk
                first = False
                self.check_lease()
                if bundle.model.num_timesteps - start < steps:
                    cursor = self._refit_during_ppo(r, reward, cursor)
            state["label_cursor"] = cursor
            self.put_metrics(r, {"seconds_ppo": ppo_seconds, "seconds_ppo_round": time.perf_counter() - t0})
            self.check_lease()
            atomic_dir(out, lambda tmp: (bundle.save(tmp), None)[1])
            bundle.close()
        self.set_phase(f"round {r + 1}: evaluating the new policy")
        bundle = load_bundle(out, self.env_id, seed=cfg.seed + r + 1)
        with self.timed(r, "evaluate"):
            mean, std = evaluate_bundle(bundle, self.env_id, cfg.eval_episodes, seed=10_000 + r + 1)
        steps_done = int(bundle.model.num_timesteps)
        bundle.close()
        self.put_metrics(r + 1, {"true_return_mean": mean, "true_return_std": std, "env_steps": float(steps_done)})
        self.round_row(r, status="done")
        self.round_row(r + 1, checkpoint=out)
        state.update(stage="publish", round=r + 1, fit_upto=None)

    # ------------------------------------------------------------------ the loop
    def step(self) -> bool:
        """Do one stage (or one poll of the wait stage); False when the run is finished."""
        self.check_lease()
        state = self.load_state()
        stage = state.get("stage", "bc")
        cfg = self.config
        # The last policy's clips are still published (operators want to see it), but the
        # worker does not wait for labels it will never train on.
        if cfg.max_rounds and int(state.get("round", 0)) >= cfg.max_rounds and stage == "wait":
            self._pick_at_finish(int(state["round"]))
            self.set_phase(f"finished: {cfg.max_rounds} rounds done")
            return False
        if stage == "bc":
            self.stage_bc(state)
        elif stage == "publish":
            self.stage_publish(state)
        elif stage == "wait":
            if not self.stage_wait(state):
                self.stop_event.wait(cfg.poll_seconds)
                return True
        elif stage == "fit":
            self.stage_fit(state)
        elif stage == "ppo":
            self.stage_ppo(state)
        else:
            raise RuntimeError(f"{self.state_path} names an unknown stage {stage!r}")
        self.save_state(state)
        return True

    def run(self, max_seconds: float | None = None) -> None:
        """Hold the lease and loop until stopped, finished, or ``max_seconds`` pass."""
        import torch

        torch.set_num_threads(1)
        random.seed(self.config.seed)
        self.acquire()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self._hb_thread.start()
        deadline = None if max_seconds is None else time.monotonic() + max_seconds
        try:
            while not self.stop_event.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                if not self.step():
                    break
        except Exception as exc:
            full = disk_full_cause(exc)
            if full is None:
                raise
            raise self._disk_full(full) from exc
        finally:
            self.stop_event.set()
            if self._hb_thread is not None:
                self._hb_thread.join(timeout=10)
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
            if not self.lost_lease.is_set():
                try:
                    self.release()
                except Exception as exc:  # do not hide why the worker stopped
                    log.warning("could not release the lease (%s); it expires by itself", exc)

    def _disk_full(self, exc: OSError) -> DiskFullError:
        """Say what happened and what to do, in the log and in the worker's phase."""
        phase = self._phase
        message = (
            f"the disk is full: no space left writing {exc.filename or 'under ' + str(self.data_dir)} ({phase}). "
            f"Nothing was lost: every stage writes to a temporary name and renames it into place, "
            f"so the last complete checkpoint and {self.state_path.name} are intact and this step "
            f"is redone when the worker starts again. Free space on the disk holding "
            f"{self.data_dir} (e.g. delete finished experiments' directories), then start the worker again."
        )
        log.error("[%s] %s", self.name, message)
        self._phase = f"disk full: free space under {self.data_dir}, then restart the worker (was: {phase})"
        return DiskFullError(message)

    def stop(self) -> None:
        self.stop_event.set()

