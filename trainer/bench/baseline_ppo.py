"""The fair ceiling: plain Stable-Baselines3 PPO on the env's own reward.

Nothing of preflab's fine-tuning is in it: the standard env (terminations on, its own time
limit), SB3's PPO with the settings commonly used for MuJoCo (``SETTINGS``: 4 envs,
VecNormalize on observations and rewards, 2×256 policy and value nets, lr 3e-4, 512
steps per env per update), and either a random start or a start from a behavioural
clone of the demos trained into that same network. It is evaluated like every run
(deterministic, fixed evaluation seeds, ``trainer.loop.evaluation.EVAL_SEED``) after each of the
run's rounds, and writes the same ``metrics.csv`` and ``state.json``, so the grid reads
it as any cell. A killed run resumes from its last finished round.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SETTINGS: dict[str, Any] = {
    "n_envs": 4,
    "n_steps": 512,
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "net_arch": [256, 256],
}
"""What the baseline runs with, saved in every run's ``config.json``."""

BC_UPDATES = 1000
BC_BATCH = 10_000
BC_STD = 0.37  # the clone's action std, as a share of each action's half range (as preflab's clone)

METRICS = ["round", "method", "env_steps", "labels", "usable_labels", "true_return_mean", "true_return_std",
           "normalized_return", "wall_time_s"]  # fmt: skip


@dataclass(frozen=True)
class BaselineConfig:
    env_id: str
    seed: int
    steps: int
    rounds: int
    eval_episodes: int
    from_clone: bool = False
    # The demos the clone learns from (LearningSettings' meaning): all bundled by default.
    demo_episodes: int = 0
    n_demo_segments: int = 0
    demo_segment_len: int = 60


def _make(config: BaselineConfig) -> tuple[Any, Any]:
    """A new SB3 PPO on ``n_envs`` standard envs behind VecNormalize."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(
        make_vec_env(config.env_id, n_envs=SETTINGS["n_envs"], seed=config.seed), gamma=SETTINGS["gamma"]
    )
    arch = SETTINGS["net_arch"]
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=SETTINGS["n_steps"],
        batch_size=SETTINGS["batch_size"],
        n_epochs=SETTINGS["n_epochs"],
        learning_rate=SETTINGS["learning_rate"],
        gamma=SETTINGS["gamma"],
        gae_lambda=SETTINGS["gae_lambda"],
        clip_range=SETTINGS["clip_range"],
        policy_kwargs={"net_arch": {"pi": arch, "vf": arch}, "activation_fn": torch.nn.Tanh},
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    return model, venv


def clone_into(model: Any, venv: Any, obs: np.ndarray, actions: np.ndarray, *, seed: int) -> float:
    """Behavioural cloning into ``model``'s policy: the observation statistics start from
    the demos', the policy mean fits the demo actions (mean squared error), and the
    action std is set to ``BC_STD`` of each action's half range. Returns the last loss."""
    import torch

    venv.obs_rms.mean = obs.mean(axis=0).astype(np.float64)
    venv.obs_rms.var = obs.var(axis=0).astype(np.float64) + 1e-8
    venv.obs_rms.count = float(len(obs))
    x = torch.as_tensor(venv.normalize_obs(obs), dtype=torch.float32)
    y = torch.as_tensor(actions, dtype=torch.float32)
    policy = model.policy
    params = [
        p
        for name, p in policy.named_parameters()
        if name != "log_std" and not name.startswith(("value_net", "mlp_extractor.value"))
    ]
    opt = torch.optim.Adam(params, lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    loss = torch.tensor(0.0)
    for _ in range(BC_UPDATES):
        idx = torch.randint(0, len(x), (min(BC_BATCH, len(x)),), generator=gen)
        mean = policy.get_distribution(x[idx]).distribution.mean
        loss = torch.mean((mean - y[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    low, high = model.action_space.low, model.action_space.high
    with torch.no_grad():
        policy.log_std.copy_(torch.as_tensor(np.log(BC_STD * (high - low) / 2), dtype=torch.float32))
    return float(loss)


class BaselineRun:
    """One baseline run in ``out``: round 0 is the start (random or the clone), each later
    round ``steps / rounds`` PPO steps, then a true-env evaluation."""

    def __init__(self, config: BaselineConfig, out: str | Path, log: Callable[[str], None] = print) -> None:
        self.config = config
        self.out = Path(out)
        self.log = log

    @property
    def method(self) -> str:
        return "sb3_ppo_bc" if self.config.from_clone else "sb3_ppo"

    def run(self) -> Path:
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import VecNormalize

        from app.contract.settings import LearningSettings
        from trainer.loop.evaluation import EVAL_SEED, evaluate_bundle, normalized_return
        from trainer.loop.start import reference_returns

        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        saved = {"kind": "sb3_ppo", "config": _as_dict(cfg), "settings": SETTINGS}
        config_path = self.out / "config.json"
        if config_path.exists() and json.loads(config_path.read_text()) != saved:
            raise ValueError(f"{self.out} holds a different run: use a new directory")
        config_path.write_text(json.dumps(saved, indent=2))
        state_path = self.out / "state.json"
        state = json.loads(state_path.read_text()) if state_path.exists() else None
        ckpts = self.out / "checkpoints"
        clock = time.perf_counter()
        if state is None:
            expert, rand = reference_returns(LearningSettings(env_id=cfg.env_id, seed=cfg.seed))
            model, venv = _make(cfg)
            if cfg.from_clone:
                demos = _demos(cfg)
                loss = clone_into(model, venv, demos.obs, demos.actions, seed=cfg.seed)
                self.log(f"BC on {len(demos.obs)} demo transitions: loss {loss:.4g}")
            state = {"completed_round": -1, "wall_time_s": 0.0, "expert_return": expert, "random_return": rand}
            self._metrics_file(reset=True)
        else:
            done = int(state["completed_round"])
            self.log(f"resuming {self.out} after round {done}")
            _drop_rows_after(self.out / "metrics.csv", done)
            ckpt = ckpts / f"round_{done:03d}"
            model, venv = _make(cfg)
            venv = VecNormalize.load(str(ckpt / "vecnormalize.pkl"), venv.venv)
            model = PPO.load(ckpt / "policy.zip", env=venv, device="cpu")
            clock -= float(state["wall_time_s"])
        per_round = -(-cfg.steps // cfg.rounds)
        for r in range(int(state["completed_round"]) + 1, cfg.rounds + 1):
            if r > 0:
                model.learn(per_round, reset_num_timesteps=False)
                self.log(f"round {r}: PPO to {model.num_timesteps} steps")
            venv.training = False
            mean, std = evaluate_bundle(_Evaluated(model, venv), cfg.env_id, cfg.eval_episodes, seed=EVAL_SEED)
            venv.training = True
            ckpt = ckpts / f"round_{r:03d}"
            ckpt.mkdir(parents=True, exist_ok=True)
            model.save(ckpt / "policy.zip")
            venv.save(str(ckpt / "vecnormalize.pkl"))
            wall = time.perf_counter() - clock
            row = {
                "round": r, "method": self.method, "env_steps": int(model.num_timesteps) if r else 0, "labels": 0,
                "usable_labels": 0, "true_return_mean": mean, "true_return_std": std,
                "normalized_return": normalized_return(mean, state["expert_return"], state["random_return"]),
                "wall_time_s": wall,
            }  # fmt: skip
            with (self.out / "metrics.csv").open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=METRICS).writerow(row)
            self.log(f"round {r}: true return {mean:.1f} ± {std:.1f}")
            state.update(completed_round=r, wall_time_s=wall)
            tmp = state_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(state, indent=2))
            tmp.replace(state_path)
        return self.out / "metrics.csv"

    def _metrics_file(self, reset: bool) -> None:
        path = self.out / "metrics.csv"
        if reset or not path.exists():
            with path.open("w", newline="") as f:
                csv.DictWriter(f, fieldnames=METRICS).writeheader()


@dataclass
class _Evaluated:
    """What ``trainer.loop.evaluation.evaluate_bundle`` evaluates: a model and its observation normaliser."""

    model: Any
    vecnorm: Any


def _as_dict(config: BaselineConfig) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(config)


def _demos(config: BaselineConfig) -> Any:
    from app.contract.settings import LearningSettings
    from trainer.loop.start import load_demos

    _, demos, _ = load_demos(
        LearningSettings(
            env_id=config.env_id, seed=config.seed, demo_episodes=config.demo_episodes,
            n_demo_segments=config.n_demo_segments, demo_segment_len=config.demo_segment_len,
        )
    )  # fmt: skip
    return demos


def _drop_rows_after(path: Path, done: int) -> None:
    """Rows of rounds after ``done`` (written before a crash, before the state was)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [row for row in csv.DictReader(f) if int(row["round"]) <= done]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRICS)
        w.writeheader()
        w.writerows(rows)
