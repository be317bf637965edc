"""Shapes shared by every stage of the trainer: demonstrations and clip segments.

One place for the on-disk formats, so that the demo collector, the importers, BC, the
clip renderer and the reward model agree on them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DEMO_FORMAT_VERSION = 1
SEGMENT_FORMAT_VERSION = 1


class DemoFormatError(ValueError):
    """A demo file is missing, unreadable or does not hold what a demo file must."""


@dataclass
class Demos:
    """Expert transitions, episodes concatenated.

    ``episode_ends[i]`` is the exclusive end index of episode ``i`` in the flat arrays,
    so episode ``i`` is ``[episode_ends[i-1], episode_ends[i])``. ``terminals[t]`` is
    True where the env terminated (not truncated) after step ``t``.
    """

    obs: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32, the env's true reward (may be all-NaN if unknown)
    terminals: np.ndarray  # (N,) bool
    episode_ends: np.ndarray  # (E,) int64
    meta: dict[str, Any] = field(default_factory=dict)  # env_id, expert_return, seed, command, source

    def __post_init__(self) -> None:
        n = len(self.obs)
        if self.obs.ndim != 2 or self.actions.ndim != 2:
            raise DemoFormatError(
                f"obs and actions must be 2-D arrays, got shapes {self.obs.shape} and {self.actions.shape}"
            )
        for name in ("actions", "rewards", "terminals"):
            if len(getattr(self, name)) != n:
                raise DemoFormatError(
                    f"'{name}' has {len(getattr(self, name))} rows but 'obs' has {n}; every transition needs all fields"
                )
        ends = np.asarray(self.episode_ends, dtype=np.int64)
        if len(ends) == 0 or ends[-1] != n or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
            raise DemoFormatError(
                f"'episode_ends' must be strictly increasing positive indices ending at {n}, got {ends[:5]}..."
            )
        self.episode_ends = ends

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episodes(self) -> list[slice]:
        starts = np.concatenate([[0], self.episode_ends[:-1]])
        return [slice(int(s), int(e)) for s, e in zip(starts, self.episode_ends)]

    def episode_returns(self) -> np.ndarray:
        return np.array([float(np.sum(self.rewards[s])) for s in self.episodes()])

    def take_episodes(self, indices: "list[int] | np.ndarray") -> "Demos":
        """A new ``Demos`` holding only the episodes at ``indices`` (in that order)."""
        spans = self.episodes()
        bad = [i for i in indices if not 0 <= int(i) < len(spans)]
        if bad or len(indices) == 0:
            raise ValueError(f"episode indices {list(indices)} are not in 0..{len(spans) - 1}")
        idx = np.concatenate([np.arange(spans[int(i)].start, spans[int(i)].stop) for i in indices])
        lengths = [spans[int(i)].stop - spans[int(i)].start for i in indices]
        return Demos(
            obs=self.obs[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            terminals=self.terminals[idx],
            episode_ends=np.cumsum(lengths).astype(np.int64),
            meta=dict(self.meta, episodes_taken=[int(i) for i in indices]),
        )

    def expert_return(self) -> float | None:
        """The demonstrator's mean episode return: from the provenance (a number, or the
        ``{"mean", "std"}`` that ``demos collect`` records), else from the rewards."""
        value = self.meta.get("expert_return")
        if isinstance(value, dict):
            value = value.get("mean")
        if value is not None:
            return float(value)
        if len(self.rewards) and not np.isnan(self.rewards).any():
            return float(np.mean(self.episode_returns()))
        return None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.meta, format_version=DEMO_FORMAT_VERSION)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            obs=self.obs.astype(np.float32),
            actions=self.actions.astype(np.float32),
            rewards=self.rewards.astype(np.float32),
            terminals=self.terminals.astype(bool),
            episode_ends=self.episode_ends.astype(np.int64),
            meta=np.array(json.dumps(meta)),
        )
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Demos":
        path = Path(path)
        if not path.exists():
            raise DemoFormatError(f"demo file {path} does not exist")
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as exc:  # zipfile/ValueError/OSError: all mean "not a demo npz"
            raise DemoFormatError(f"{path} is not a readable .npz demo file: {exc}") from exc
        required = ("obs", "actions", "rewards", "terminals", "episode_ends")
        missing = [k for k in required if k not in data.files]
        if missing:
            raise DemoFormatError(f"{path} lacks the demo field(s) {missing}; it holds {sorted(data.files)}")
        meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
        return cls(
            obs=data["obs"].astype(np.float32),
            actions=data["actions"].astype(np.float32),
            rewards=data["rewards"].astype(np.float32),
            terminals=data["terminals"].astype(bool),
            episode_ends=data["episode_ends"],
            meta=meta,
        )


@dataclass
class Segment:
    """A fixed-length piece of one rollout: what a clip shows and what the reward model scores.

    ``qpos``/``qvel`` are the MuJoCo state before each step, enough to re-render the
    segment without re-running the policy.
    """

    obs: np.ndarray  # (T, obs_dim) observation each action was taken in
    actions: np.ndarray  # (T, act_dim)
    true_rewards: np.ndarray  # (T,)
    qpos: np.ndarray  # (T, nq)
    qvel: np.ndarray  # (T, nv)
    env_id: str
    meta: dict[str, Any] = field(default_factory=dict)  # round, policy checkpoint, seed, episode, start step

    @property
    def n_steps(self) -> int:
        return len(self.actions)

    @property
    def true_return(self) -> float:
        return float(np.sum(self.true_rewards))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.meta, env_id=self.env_id, format_version=SEGMENT_FORMAT_VERSION)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            obs=self.obs.astype(np.float32),
            actions=self.actions.astype(np.float32),
            true_rewards=self.true_rewards.astype(np.float32),
            qpos=self.qpos.astype(np.float64),
            qvel=self.qvel.astype(np.float64),
            meta=np.array(json.dumps(meta)),
        )
        tmp.replace(path)
        return path

    @classmethod
    def synthetic(cls, rng: np.random.Generator, n_steps: int, **meta: Any) -> "Segment":
        """Random contents with Hopper-v5's shapes (11-d observations, 3-d actions), for
        tests and load benchmarks that store and pair segments without simulating any."""
        return cls(
            obs=rng.standard_normal((n_steps, 11)).astype(np.float32),
            actions=rng.uniform(-1, 1, (n_steps, 3)).astype(np.float32),
            true_rewards=rng.uniform(0, 1, n_steps).astype(np.float32),
            qpos=rng.standard_normal((n_steps, 6)),
            qvel=rng.standard_normal((n_steps, 6)),
            env_id="Hopper-v5",
            meta=meta,
        )

    @classmethod
    def load(cls, path: str | Path) -> "Segment":
        data = np.load(Path(path), allow_pickle=False)
        meta = json.loads(str(data["meta"]))
        return cls(
            obs=data["obs"],
            actions=data["actions"],
            true_rewards=data["true_rewards"],
            qpos=data["qpos"],
            qvel=data["qvel"],
            env_id=meta.pop("env_id"),
            meta=meta,
        )
