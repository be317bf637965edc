"""Training an expert: an SB3 policy (PPO, SAC or TD3) on an env's true reward, with
progress lines, periodic evaluations, checkpoints, stopping on a signal, resuming, and
the choice of what becomes the expert.

``train_expert(config)`` runs the steps in order: start (a new model, or the newest
checkpoint's), learn (the schedule runs at the start of each rollout), export (the best
or the last model into the expert directory) and describe (evaluate it, write
``expert.json``). ``train_log.csv`` in the expert directory gets one row per periodic
evaluation.
"""

from __future__ import annotations

import contextlib
import csv
import platform
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from trainer.experts.checkpoints import (
    Checkpoint,
    atomic_replace,
    clear_best,
    latest_checkpoint,
    load_checkpoint,
    read_best,
    save_best,
    save_checkpoint,
    write_json,
)
from trainer.experts.hyperparameters import (
    OFF_POLICY,
    PREFLAB_KEYS,
    ExpertConfig,
    algo_class,
    check_algo,
    check_settings,
    default_hyperparams,
    uses_vecnormalize,
)
from trainer.experts.loading import (
    EXPERT_META_FILE,
    MODEL_FILE,
    VECNORM_FILE,
    IdentityObsNormalizer,
    evaluate_policy,
    load_policy,
)

if TYPE_CHECKING:  # heavy imports stay out of module import time
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

TRAIN_LOG_FILE = "train_log.csv"

Log = Callable[[str], None]


@dataclass
class ExpertResult:
    """What ``train_expert`` produced: where it is and how good it is."""

    out_dir: Path
    timesteps: int  # steps the saved policy had trained for (the best one's, when the best is kept)
    mean_return: float
    std_return: float
    wall_time_s: float
    algo: str = "ppo"
    trained_timesteps: int = 0  # steps the run trained for in all


class _StopRequested(Exception):
    """Raised inside SB3's ``learn`` at a safe point once SIGTERM/SIGINT asked the run to stop."""


class _StopFlag:
    requested: str | None = None  # the signal's name


# --------------------------------------------------------------------------- the model


def _float32_observations(env: Any) -> Any:
    """MuJoCo observations are float64, but SB3 networks compute in float32 anyway; a
    float32 replay buffer is half the size (Humanoid, 1M transitions: 2.9 GB, not 5.7)."""
    import gymnasium as gym

    space = env.observation_space
    if space.dtype == np.float32:
        return env
    box = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    return gym.wrappers.TransformObservation(env, lambda obs: np.asarray(obs, dtype=np.float32), box)


def _make_vec_env(env_id: str, seed: int, n_envs: int, algo: str = "ppo"):
    from stable_baselines3.common.env_util import make_vec_env

    # make_vec_env wraps each env in Monitor first (inside VecNormalize and the dtype
    # wrapper), so the episode returns SB3 logs are the true, unnormalised ones.
    wrapper = _float32_observations if algo in OFF_POLICY else None
    return make_vec_env(env_id, n_envs=n_envs, seed=seed, wrapper_class=wrapper)


def _resolve_policy_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    import torch.nn as nn

    out = dict(kwargs)
    act = out.get("activation_fn")
    if isinstance(act, str):
        table = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
        if act not in table:
            raise ValueError(f"unknown activation_fn {act!r}; use one of {sorted(table)}")
        out["activation_fn"] = table[act]
    return out


def _build_model(algo: str, params: dict[str, Any], venv: Any, seed: int) -> BaseAlgorithm:
    check_settings(algo, params)
    kwargs = {k: v for k, v in params.items() if k not in PREFLAB_KEYS[algo]}
    kwargs["policy_kwargs"] = _resolve_policy_kwargs(kwargs.get("policy_kwargs") or {})
    if isinstance(kwargs.get("train_freq"), list):  # JSON has no tuples: [1, "episode"]
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        n, std = venv.action_space.shape[0], float(params.get("action_noise_std", 0.1))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n)) if std > 0 else None
    try:
        return algo_class(algo)("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
    except (TypeError, ValueError, AssertionError) as exc:
        raise ValueError(f"cannot build {algo.upper()} with these settings: {exc}") from exc


# --------------------------------------------------------------------------- the run


def train_expert(config: ExpertConfig, *, log: Log = print, command: str | None = None) -> ExpertResult:
    """Train an expert as ``config`` says (:class:`ExpertConfig`) on its env's true reward
    and save it to ``config.out_dir``; ``command`` (default: this process's) is recorded.

    Checkpoints go to ``config.ckpt_dir`` every ``checkpoint_every`` steps and when SIGTERM
    or SIGINT asks the run to stop (the process then raises KeyboardInterrupt). For SAC/TD3
    the newest checkpoint also holds the replay buffer unless ``replay_buffer_checkpoints``
    is False. Every ``eval_every`` steps (0: never) the policy plays ``eval_every_episodes``
    deterministic episodes (the same seeds each time); the row goes to
    ``out_dir/train_log.csv`` and the best model so far is kept in the checkpoint dir.
    ``final_model`` picks what becomes the expert: "best" (default for SAC/TD3) or "last"
    (default for PPO). The expert is then evaluated on ``eval_episodes`` fresh episodes for
    ``expert.json``.
    """
    import torch

    torch.set_num_threads(1)
    command = command if command is not None else shlex.join(sys.argv)
    start = _start(config, log)
    run = _Run(config, start, _run_state(config, start, command), log)
    _learn(run)
    train_wall = run.wall()
    expert, normalizer, steps = _export(run)
    meta = _describe(run, expert, normalizer, steps, train_wall)
    write_json(config.out_dir / EXPERT_META_FILE, meta)
    trained = meta["trained_timesteps"]
    picked = (
        f"the best model (at {steps:,d} of {trained:,d} steps)"
        if run.used_best
        else f"the last model ({trained:,d} steps)"
    )
    log(
        f"{start.algo.upper()} expert saved to {config.out_dir}: {picked}, eval return "
        f"{meta['eval']['mean_return']:.1f} ± {meta['eval']['std_return']:.1f} over {config.eval_episodes} episodes, "
        f"{train_wall / 60:.1f} min"
    )
    return ExpertResult(
        config.out_dir, steps, meta["eval"]["mean_return"], meta["eval"]["std_return"], train_wall, start.algo, trained
    )


@dataclass
class _Start:
    """Where an invocation starts: a new model, or the one in the run's newest checkpoint."""

    algo: str
    seed: int
    n_envs: int
    params: dict[str, Any]  # the algorithm's settings, as the run records them
    model: BaseAlgorithm
    resumed_from: Checkpoint | None = None
    prior_wall: float = 0.0  # training wall time of the earlier invocations
    prior_commands: list[str] = field(default_factory=list)
    refill: int = 0  # transitions to collect before SAC/TD3 trains again (resumed without a buffer)

    @property
    def done_steps(self) -> int:
        return self.resumed_from.timesteps if self.resumed_from is not None else 0


def _start(config: ExpertConfig, log: Log) -> _Start:
    """A new model, or with ``config.resume`` the newest checkpoint's (FileNotFoundError if none)."""
    if not config.resume:
        return _new_model(config)
    latest = latest_checkpoint(config.ckpt_dir)
    if latest is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {config.ckpt_dir}; start without --resume")
    return _resumed_model(config, latest, log)


def _new_model(config: ExpertConfig) -> _Start:
    from stable_baselines3.common.vec_env import VecNormalize

    algo, params = config.new_run_settings()
    venv = _make_vec_env(config.env_id, config.seed, config.n_envs, algo)
    if uses_vecnormalize(algo):
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=params.get("gamma", 0.99))
    model = _build_model(algo, params, venv, config.seed)
    clear_best(config.ckpt_dir)  # a new run's best starts from nothing
    return _Start(algo, config.seed, config.n_envs, params, model)


def _resumed_model(config: ExpertConfig, latest: Checkpoint, log: Log) -> _Start:
    """The run of ``latest`` with the algorithm, seed, env count and settings it started with."""
    state, env_id, ckpt_dir = latest.state, config.env_id, config.ckpt_dir
    if state.get("env_id", env_id) != env_id:
        raise ValueError(f"checkpoints in {ckpt_dir} are for {state['env_id']!r}, not {env_id!r}")
    algo = check_algo(state.get("algo", "ppo"))
    if config.algo is not None and config.algo != algo:
        raise ValueError(
            f"checkpoints in {ckpt_dir} were trained with {algo}, not {config.algo}; "
            f"resume with --algo {algo} (or leave --algo out), or start a new run in another checkpoint dir"
        )
    seed = int(state.get("seed", config.seed))
    n_envs = int(state.get("n_envs", config.n_envs))
    params = state.get("hyperparams") or default_hyperparams(env_id, algo)
    prior_wall = float(state.get("wall_time_s", 0.0))
    prior_commands = list(state.get("commands") or ([state["command"]] if "command" in state else []))
    venv = _make_vec_env(env_id, seed + latest.timesteps, n_envs, algo)
    model, refill, note = load_checkpoint(latest, algo, params, venv)
    log(
        f"resuming {env_id} from {latest.model.name} ({algo.upper()}, {latest.timesteps} steps, {prior_wall:.0f} s so far{note})"
    )
    return _Start(algo, seed, n_envs, params, model, latest, prior_wall, prior_commands, refill)


def _run_state(config: ExpertConfig, start: _Start, command: str) -> dict[str, Any]:
    """What every checkpoint records about the run (``expert_state_N_steps.json``)."""
    return {
        "env_id": config.env_id,
        "algo": start.algo,
        "normalize_obs": uses_vecnormalize(start.algo),
        "seed": start.seed,
        "n_envs": start.n_envs,
        "hyperparams": start.params,
        "total_timesteps": config.total_timesteps,
        "replay_buffer_checkpoints": start.algo in OFF_POLICY and config.replay_buffer_checkpoints,
        "command": command,
        "commands": [*start.prior_commands, command],  # every invocation that trained this run
    }


class _Run:
    """One invocation's training: the model, its clock, checkpoints and periodic evaluations."""

    def __init__(self, config: ExpertConfig, start: _Start, state: dict[str, Any], log: Log) -> None:
        self.config, self.start, self.state, self.log = config, start, state, log
        self.model = start.model
        self.ckpt_dir = config.ckpt_dir
        self.off_policy = start.algo in OFF_POLICY
        self.rule = config.final_model or ("best" if self.off_policy else "last")
        self.eval_seed = start.seed + 2_000_000  # the same episodes at every periodic evaluation
        self.log_path = config.out_dir / TRAIN_LOG_FILE
        _start_train_log(self.log_path, start.done_steps if start.resumed_from is not None else None)
        self.best = read_best(self.ckpt_dir)
        self.last_eval = start.done_steps  # steps at the latest periodic evaluation
        self.used_best = False
        self.t0 = time.monotonic()
        self.stop = _StopFlag()

    def wall(self) -> float:
        """Training wall time of the whole run so far, earlier invocations included."""
        return self.start.prior_wall + time.monotonic() - self.t0

    def normalizer(self) -> Any:
        return self.model.get_vec_normalize_env() or IdentityObsNormalizer()

    def checkpoint(self) -> None:
        state = dict(self.state, wall_time_s=self.wall())
        save_checkpoint(
            self.model, self.ckpt_dir, state, self.config.keep_checkpoints, self.state["replay_buffer_checkpoints"]
        )

    def resume_updates(self) -> None:
        """SAC/TD3 refilling an empty buffer trains with 0 gradient steps; back to the run's."""
        off_policy: Any = self.model  # SAC/TD3: only they refill
        if self.start.refill and off_policy.gradient_steps == 0:
            off_policy.gradient_steps = self.start.params.get("gradient_steps", 1)

    def periodic_eval(self, steps: int, rate: float | None) -> None:
        """Play the evaluation episodes, add the row to train_log.csv, keep the model if best."""
        episodes = self.config.eval_every_episodes
        returns, lengths = evaluate_policy(
            self.model, self.normalizer(), self.config.env_id, episodes, seed=self.eval_seed
        )
        mean, std = float(np.mean(returns)), float(np.std(returns))
        train_eps = [e["r"] for e in self.model.ep_info_buffer or []]
        _append_train_log(self.log_path, {
            "steps": steps, "wall_s": round(self.wall(), 1), "eval_return_mean": round(mean, 2), "eval_return_std": round(std, 2),
            "eval_length_mean": round(float(np.mean(lengths)), 1),
            "train_return_mean": round(float(np.mean(train_eps)), 2) if train_eps else "",
            "steps_per_s": round(rate, 1) if rate else "",
        })  # fmt: skip
        is_best = self.best is None or mean > float(self.best["eval_return_mean"])
        if is_best:
            self.best = {"timesteps": steps, "eval_return_mean": mean, "eval_return_std": std, "episodes": episodes}
            save_best(self.model, self.ckpt_dir, self.best)
        self.log(
            f"eval at {steps:,d} steps: return {mean:.1f} ± {std:.1f} over {episodes} episodes{'  (best so far)' if is_best else ''}"
        )


def _schedule(run: _Run) -> BaseCallback:
    """The callback that runs the progress lines, evaluations, checkpoints and signal stops."""
    from stable_baselines3.common.callbacks import BaseCallback

    config, done_steps, total = run.config, run.start.done_steps, run.config.total_timesteps

    class _Schedule(BaseCallback):
        """All of it happens at the start of a rollout: after the previous steps were stored
        and trained on, so a checkpoint's step count, model and replay buffer agree.
        For SAC/TD3 (train_freq 1) that is every step; for PPO every n_steps.
        """

        def __init__(self) -> None:
            super().__init__()
            self._last_log = self._last_ckpt = done_steps
            self._t_eval, self._n_eval = time.monotonic(), done_steps
            self._t_log, self._n_log = time.monotonic(), done_steps

        def _on_rollout_start(self) -> None:
            if run.stop.requested:
                raise _StopRequested(run.stop.requested)
            n, refill = self.model.num_timesteps, run.start.refill
            off_policy: Any = self.model  # SAC/TD3: only they refill
            if refill and off_policy.gradient_steps == 0 and off_policy.replay_buffer.size() >= refill:
                off_policy.gradient_steps = run.start.params.get("gradient_steps", 1)
                run.log(f"replay buffer refilled ({refill:,d} transitions) at {n:,d} steps; updates resume")
            if n // config.log_every > self._last_log // config.log_every:
                now = time.monotonic()
                rate = (n - self._n_log) / max(now - self._t_log, 1e-9)
                eps = [e["r"] for e in self.model.ep_info_buffer or []]
                ret = (
                    f"mean return {np.mean(eps):8.1f} (last {len(eps)} episodes)" if eps else "no episode finished yet"
                )
                eta = (total - n) / max(rate, 1e-9)
                run.log(f"{n:>9,d}/{total:,d} steps  {rate:6.0f} steps/s  {ret}  eta {eta / 60:5.1f} min")
                self._last_log, self._t_log, self._n_log = n, now, n
            if config.eval_every and n // config.eval_every > run.last_eval // config.eval_every:
                now = time.monotonic()
                run.periodic_eval(n, (n - self._n_eval) / max(now - self._t_eval, 1e-9))
                run.last_eval = self._n_eval = n
                self._t_eval = time.monotonic()  # the rate excludes evaluation time
            if n // config.checkpoint_every > self._last_ckpt // config.checkpoint_every:
                run.checkpoint()
                self._last_ckpt = n

        def _on_step(self) -> bool:
            if run.stop.requested and not run.off_policy:
                raise _StopRequested(run.stop.requested)  # PPO: drop the partial rollout, as a checkpoint would
            return True

    return _Schedule()


def _learn(run: _Run) -> None:
    """Train up to the total, checkpoint, and evaluate the final model; on SIGTERM/SIGINT
    checkpoint and raise KeyboardInterrupt."""
    config, model = run.config, run.model
    remaining = config.total_timesteps - int(model.num_timesteps)
    schedule = _schedule(run)
    try:
        with _graceful_stop(run.stop):
            if remaining > 0:
                run.log(
                    f"training {run.start.algo.upper()} on {config.env_id}: {remaining:,d} steps to go, checkpoints in {run.ckpt_dir}"
                )
                if run.start.refill:
                    cast(Any, model).gradient_steps = 0  # SAC/TD3: no updates until the buffer refills
                model.learn(total_timesteps=remaining, callback=schedule, reset_num_timesteps=False)
                run.resume_updates()
                run.checkpoint()
            steps = int(model.num_timesteps)
            if config.eval_every and (run.best is None or steps != run.last_eval):
                run.periodic_eval(steps, None)  # the final model is a candidate like the others
    except _StopRequested as exc:
        run.resume_updates()
        run.checkpoint()
        run.log(f"interrupted ({exc}) at {model.num_timesteps:,d} steps; checkpoint saved, continue with --resume")
        raise KeyboardInterrupt from None


def _export(run: _Run) -> tuple[BaseAlgorithm, Any, int]:
    """Write the expert (the best-evaluated or the last model) into the expert directory;
    returns it loaded for acting, its normaliser and its step count."""
    out_dir, ckpt_dir, algo, model = run.config.out_dir, run.ckpt_dir, run.start.algo, run.model
    out_dir.mkdir(parents=True, exist_ok=True)
    trained = int(model.num_timesteps)
    best = run.best = read_best(ckpt_dir)
    run.used_best = run.rule == "best" and best is not None and int(best["timesteps"]) != trained
    if run.rule == "best" and best is None:
        run.log("no periodic evaluation to pick the best model from (eval_every 0): the expert is the last model")
    if best is not None and run.used_best:
        steps = int(best["timesteps"])
        atomic_replace(out_dir / MODEL_FILE, lambda p: shutil.copyfile(ckpt_dir / f"best_{steps}_steps.zip", p))
        if uses_vecnormalize(algo):
            atomic_replace(
                out_dir / VECNORM_FILE, lambda p: shutil.copyfile(ckpt_dir / f"best_vecnormalize_{steps}_steps.pkl", p)
            )
        vecnorm = out_dir / VECNORM_FILE if uses_vecnormalize(algo) else None
        expert, expert_norm = load_policy(algo, out_dir / MODEL_FILE, vecnorm, run.config.env_id)
    else:
        steps = trained
        atomic_replace(out_dir / MODEL_FILE, lambda p: model.save(str(p)))
        stats = model.get_vec_normalize_env()
        if stats is not None:
            atomic_replace(out_dir / VECNORM_FILE, lambda p: stats.save(str(p)))
        expert, expert_norm = model, run.normalizer()
    if not uses_vecnormalize(algo):
        (out_dir / VECNORM_FILE).unlink(missing_ok=True)  # left by an earlier PPO expert in this dir
    return expert, expert_norm, steps


def _describe(run: _Run, expert: BaseAlgorithm, normalizer: Any, steps: int, train_wall: float) -> dict[str, Any]:
    """Evaluate the expert on fresh episodes; its ``expert.json``."""
    config, start, best = run.config, run.start, run.best
    eval_seed = start.seed + 1_000_000
    returns, lengths = evaluate_policy(expert, normalizer, config.env_id, config.eval_episodes, seed=eval_seed)
    return {
        "env_id": config.env_id,
        "algo": start.algo,
        "normalize_obs": uses_vecnormalize(start.algo),
        "timesteps": steps,
        "trained_timesteps": int(run.model.num_timesteps),
        "seed": start.seed,
        "n_envs": start.n_envs,
        "hyperparams": start.params,
        "eval": {
            "episodes": config.eval_episodes,
            "deterministic": True,
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "mean_length": float(np.mean(lengths)),
            "seed": eval_seed,
        },
        "selection": {
            "rule": run.rule if best is not None else "last",
            "timesteps": steps,
            "periodic_eval": {
                "every": config.eval_every,
                "episodes": config.eval_every_episodes,
                "seed": run.eval_seed,
                "deterministic": True,
            },
            "best": best,
        },
        "train_log": TRAIN_LOG_FILE,
        "wall_time_s": round(train_wall, 1),
        "command": run.state["command"],
        "commands": run.state["commands"],
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
    }


# --------------------------------------------------------------------------- the train log


_LOG_COLUMNS = [
    "steps",
    "wall_s",
    "eval_return_mean",
    "eval_return_std",
    "eval_length_mean",
    "train_return_mean",
    "steps_per_s",
]


def _start_train_log(path: Path, resumed_steps: int | None) -> None:
    """A fresh run starts ``train_log.csv`` anew; a resumed one keeps the rows up to its
    checkpoint (the training after it is done again)."""
    rows: list[dict[str, str]] = []
    if resumed_steps is not None and path.is_file():
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                with contextlib.suppress(TypeError, ValueError):
                    if int(row["steps"]) <= resumed_steps:
                        rows.append(row)

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, _LOG_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_replace(path, write)


def _append_train_log(path: Path, row: dict[str, Any]) -> None:
    with path.open("a", newline="") as f:
        csv.DictWriter(f, _LOG_COLUMNS, extrasaction="ignore").writerow(row)


# --------------------------------------------------------------------------- stopping and provenance


@contextlib.contextmanager
def _graceful_stop(flag: _StopFlag) -> Iterator[_StopFlag]:
    """SIGTERM (``kill``, a container stop) and SIGINT (Ctrl-C) ask training to stop.

    The training callback stops it at its next safe point and a checkpoint is written
    (signals during a checkpoint write just wait for it). A second signal stops at once
    (KeyboardInterrupt) without a new checkpoint; the previous one stays loadable.
    """
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: Any) -> None:
        if flag.requested is not None:
            raise KeyboardInterrupt
        flag.requested = signal.Signals(signum).name

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _versions() -> dict[str, str]:
    import gymnasium
    import mujoco
    import stable_baselines3
    import torch

    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
        "torch": torch.__version__,
    }
