"""Behavioural cloning into the actor of an SB3 PPO policy.

BC trains the PPO's own ``policy`` object, so PPO fine-tuning continues from exactly
the cloned network (SB3 has no "start PPO from this BC net" API; sharing the object is
the way). Choices, and why (also in docs/trainer.md):

- **Network**: PPO ``MlpPolicy`` with ``net_arch=dict(pi=[256,256,256], vf=[256,256,256])``,
  tanh: three hidden layers for the policy as in the paper, and a critic of the same size
  trained separately (value warm-up in ``trainer.ppo``).
- **Loss**: mean squared error between the Gaussian's mean and the demo action. Experts
  are (near) deterministic, so the negative log-likelihood with a learned std would push
  log_std towards −∞ on a few hundred transitions and leave PPO nothing to explore with.
  MSE is the NLL with a fixed std.
- **log_std after BC**: set to ``log_std`` (default −1, std ≈ 0.37 on actions in [−1, 1]):
  PPO then samples near the demos. A cloned policy left at log_std 0 acts nearly randomly.
  With ``log_std_scaled`` the std is 0.37 × each action's half range (Humanoid's actions
  lie in [−0.4, 0.4]).
- **Batch size**: 10 000 (the paper's), or the whole dataset when smaller; the number of
  gradient steps is fixed (``n_updates``) so five 60-step segments train as long as
  fifty episodes do.
- **Observation normalisation**: mean/var of the demo observations (std floored at
  ``min_obs_std``, so a near-constant feature does not explode off the demos), stored as
  an SB3 ``VecNormalize`` with ``training=False``: frozen, because the actor's input
  mapping must stay the one BC fitted; running stats would drift under it during PPO.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.types import Demos


@dataclass
class BCConfig:
    """Settings of one BC fit."""

    batch_size: int = 10_000
    n_updates: int = 1000
    """Gradient steps in total; epochs = ceil(n_updates / batches per epoch)."""
    lr: float = 1e-3
    log_std: float = -1.0
    """The actor's log std after BC (the exploration PPO starts with)."""
    log_std_scaled: bool = False
    """Add the log of each action's half range to ``log_std``: std 0.37 × half range. The
    same on Hopper (actions in [−1, 1]); on Humanoid (actions in [−0.4, 0.4]) a std of 0.37
    is nearly uniform noise: the cloned policy scored 565 with its mean action but 158
    sampled (random actions: 118), and 365 at this scaling (std 0.15)."""
    val_fraction: float = 0.0
    """Transitions held out to report a validation loss (0: none)."""
    val_episode_fraction: float = 0.0
    """Whole demo episodes held out (this share of them, at least one; 0: none; used by
    :func:`clone`, overrides ``val_fraction``). Neighbouring steps of one episode are
    nearly the same state, so held-out steps of a training episode would measure recall,
    not generalisation."""
    patience: int = 0
    """With a validation set: stop once this many updates pass without a new lowest
    validation loss, and keep the weights of the lowest (0: train all ``n_updates`` and
    keep the last)."""
    min_obs_std: float = 0.05


def exploration_log_std(action_space: Any, config: BCConfig) -> np.ndarray:
    """Per-action log std BC leaves the policy with (``BCConfig.log_std``/``log_std_scaled``)."""
    dims = int(np.prod(action_space.shape))
    log_std = np.full(dims, config.log_std, dtype=np.float64)
    if config.log_std_scaled:
        half = (np.asarray(action_space.high, dtype=np.float64) - np.asarray(action_space.low, dtype=np.float64)) / 2
        half = half.reshape(-1)
        if not np.all(np.isfinite(half) & (half > 0)):
            raise ValueError("log_std_scaled needs a bounded action space")
        log_std += np.log(half)
    return log_std


@dataclass
class BCReport:
    """The loss curve (one row per epoch) and the final losses."""

    rows: list[dict[str, float]] = field(default_factory=list)
    n_train: int = 0
    n_val: int = 0
    seconds: float = 0.0
    best: dict[str, float] = field(default_factory=dict)
    """The row (epoch, updates, losses) whose weights the actor kept, with early stopping."""

    @property
    def train_loss(self) -> float:
        return self.rows[-1]["train_loss"] if self.rows else float("nan")

    @property
    def val_loss(self) -> float:
        return self.rows[-1]["val_loss"] if self.rows else float("nan")


def obs_stats(obs: np.ndarray, min_std: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of demo observations, the std floored at ``min_std``."""
    obs = np.asarray(obs, dtype=np.float64)
    return obs.mean(axis=0), np.maximum(obs.var(axis=0), min_std**2)


def train_bc(
    policy: Any,
    obs: np.ndarray,
    actions: np.ndarray,
    *,
    config: BCConfig | None = None,
    rng: np.random.Generator,
    log_path: str | Path | None = None,
    val_mask: np.ndarray | None = None,
) -> BCReport:
    """Fit the actor mean of an SB3 ``ActorCriticPolicy`` to (normalised obs, action) pairs.

    Only the actor (policy MLP and action head) is trained; the critic is untouched.
    Afterwards ``policy.log_std`` is set to ``config.log_std``. Writes the per-epoch loss
    curve to ``log_path`` (CSV: epoch, updates, train_loss, val_loss) when given.
    ``val_mask`` (one bool per transition) names the validation transitions instead of
    ``config.val_fraction``. With a validation set and ``config.patience``, training stops
    early and the actor keeps the weights of its lowest validation loss (``report.best``).
    """
    from trainer.ppo import actor_parameters, mean_actions

    config = config or BCConfig()
    torch.set_num_threads(1)
    start_time = time.perf_counter()
    obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
    act_t = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if len(obs_t) != len(act_t) or len(obs_t) == 0:
        raise ValueError(f"BC needs as many observations as actions (got {len(obs_t)} and {len(act_t)})")
    perm = rng.permutation(len(obs_t))
    if val_mask is not None:
        mask = np.asarray(val_mask, dtype=bool)
        if mask.shape != (len(obs_t),):
            raise ValueError(f"val_mask has {mask.shape} entries for {len(obs_t)} transitions")
        val_idx, train_idx = perm[mask[perm]], perm[~mask[perm]]
    else:
        n_val = round(config.val_fraction * len(obs_t)) if config.val_fraction > 0 else 0
        val_idx, train_idx = perm[:n_val], perm[n_val:]
    n_val = len(val_idx)
    if len(train_idx) == 0:
        raise ValueError("val_fraction leaves no transitions to train on")
    params = [p for p in actor_parameters(policy) if p is not getattr(policy, "log_std", None)]
    opt = torch.optim.Adam(params, lr=config.lr)
    bs = min(config.batch_size, len(train_idx))
    batches_per_epoch = math.ceil(len(train_idx) / bs)
    n_epochs = max(1, math.ceil(config.n_updates / batches_per_epoch))
    report = BCReport(n_train=len(train_idx), n_val=n_val)
    policy.set_training_mode(True)
    updates = 0
    early = n_val > 0 and config.patience > 0
    best_loss, best_state = math.inf, None
    for epoch in range(n_epochs):
        order = train_idx[rng.permutation(len(train_idx))]
        total, count = 0.0, 0
        for b in range(batches_per_epoch):
            idx = torch.as_tensor(order[b * bs : (b + 1) * bs])
            loss = torch.nn.functional.mse_loss(mean_actions(policy, obs_t[idx]), act_t[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            updates += 1
            total += loss.item() * len(idx)
            count += len(idx)
        val_loss = float("nan")
        if n_val:
            with torch.no_grad():
                vi = torch.as_tensor(val_idx)
                val_loss = float(torch.nn.functional.mse_loss(mean_actions(policy, obs_t[vi]), act_t[vi]))
        report.rows.append({"epoch": epoch, "updates": updates, "train_loss": total / count, "val_loss": val_loss})
        if early:
            if val_loss < best_loss:
                best_loss, report.best = val_loss, dict(report.rows[-1])
                best_state = [p.detach().clone() for p in params]
            elif updates - int(report.best["updates"]) >= config.patience:
                break
    if early and best_state is not None:
        with torch.no_grad():
            for p, saved in zip(params, best_state, strict=True):
                p.copy_(saved)
    policy.set_training_mode(False)
    with torch.no_grad():
        policy.log_std.copy_(
            torch.as_tensor(exploration_log_std(policy.action_space, config), dtype=policy.log_std.dtype)
        )
    policy.optimizer.zero_grad(set_to_none=True)
    report.seconds = time.perf_counter() - start_time
    if log_path is not None:
        path = Path(log_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["epoch", "updates", "train_loss", "val_loss"])
            w.writeheader()
            w.writerows(report.rows)
    return report


def held_out_episodes(demos: Demos, fraction: float, seed: int) -> np.ndarray:
    """One bool per transition: the ``fraction`` of ``demos``' episodes (at least one)
    held out for validation, drawn by ``seed``. A file of one episode cannot spare one."""
    n = demos.n_episodes
    if n < 2:
        raise ValueError(f"holding out demo episodes for validation needs at least 2 episodes; the demos have {n}")
    k = min(n - 1, max(1, round(fraction * n)))
    chosen = np.random.default_rng([seed, 13]).choice(n, k, replace=False)
    mask = np.zeros(len(demos.obs), dtype=bool)
    for ep in (list(demos.episodes())[int(i)] for i in chosen):
        mask[ep.start : ep.stop] = True
    return mask


def clone(
    demos: Demos,
    env_id: str,
    out_dir: str | Path | None = None,
    *,
    seed: int = 0,
    config: BCConfig | None = None,
    ppo_config: Any = None,
) -> tuple[Any, BCReport]:
    """BC from ``demos`` into a fresh PPO; returns ``(PolicyBundle, BCReport)``.

    With ``out_dir`` the policy directory is written: ``policy.zip``,
    ``vecnormalize.pkl`` (obs stats of the demos, frozen), ``ppo_config.json``,
    ``bc_loss.csv`` (the per-epoch curve) and ``bc.json`` (settings and final losses).
    """
    from trainer.ppo import new_bundle

    config = config or BCConfig()
    demo_env = demos.meta.get("env_id")
    if demo_env and demo_env != env_id:
        raise ValueError(f"the demos are for {demo_env}, not {env_id}; pass demos recorded on {env_id}")
    # The policy sees observations through these frozen statistics for the rest of its life.
    mean, var = obs_stats(demos.obs, config.min_obs_std)
    bundle = new_bundle(env_id, seed=seed, config=ppo_config, obs_mean=mean, obs_var=var)
    obs_shape = bundle.vecnorm.observation_space.shape
    assert obs_shape is not None  # a Box observation space has a shape
    if demos.obs.shape[1] != obs_shape[0]:
        raise ValueError(f"demo observations have {demos.obs.shape[1]} features but {env_id} observes {obs_shape[0]}")
    norm_obs = bundle.vecnorm.normalize_obs(demos.obs.astype(np.float32))
    assert isinstance(norm_obs, np.ndarray)  # an array in, an array out (dicts are for dict spaces)
    log_path = Path(out_dir) / "bc_loss.csv" if out_dir is not None else None
    val_mask = held_out_episodes(demos, config.val_episode_fraction, seed) if config.val_episode_fraction > 0 else None
    report = train_bc(
        bundle.model.policy,
        norm_obs,
        demos.actions,
        config=config,
        rng=np.random.default_rng(seed),
        log_path=log_path,
        val_mask=val_mask,
    )
    if out_dir is not None:
        bundle.save(out_dir)
        info = {
            "env_id": env_id,
            "seed": seed,
            "n_transitions": len(demos.obs),
            "n_episodes": int(demos.n_episodes),
            "config": asdict(config),
            "train_loss": report.train_loss,
            "val_loss": report.val_loss,
            "kept": report.best or None,
            "seconds": report.seconds,
            "demo_meta": {k: v for k, v in demos.meta.items() if isinstance(v, (str, int, float, bool))},
        }
        (Path(out_dir) / "bc.json").write_text(json.dumps(info, indent=2))
    return bundle, report
