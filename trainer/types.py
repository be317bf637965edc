"""Shapes shared by every stage of the trainer: demonstrations and clip segments.

One place for the on-disk formats, so that the demo collector, the importers, BC, the
clip renderer and the reward model agree on them.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DEMO_FORMAT_VERSION = 1
SEGMENT_FORMAT_VERSION = 1


class DemoFormatError(ValueError):
    """A demo file is missing, unreadable or does not hold what a demo file must."""


# A demo file's arrays, unpacked, may not exceed this (a few MB compress to gigabytes).
MAX_DEMO_BYTES_ENV = "PREFLAB_MAX_DEMO_BYTES"
DEFAULT_MAX_DEMO_BYTES = 2 * 1024**3


def max_demo_bytes() -> int:
    raw = os.environ.get(MAX_DEMO_BYTES_ENV, "")
    try:
        return int(raw) if raw else DEFAULT_MAX_DEMO_BYTES
    except ValueError:
        raise DemoFormatError(f"{MAX_DEMO_BYTES_ENV}={raw!r} is not a whole number of bytes") from None


def check_npz_size(path: Path, limit: int | None = None) -> None:
    """Refuse an .npz whose arrays would unpack to more than ``limit`` bytes, from each
    member's own header (shape × item size) before any array is read, and any member that
    is a pickled object array or declares more data than it holds. Not a zip: nothing to
    check here (``np.load`` then says what the file is)."""
    limit = max_demo_bytes() if limit is None else limit
    total = 0
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                name = info.filename[: -len(".npy")]
                with archive.open(info) as member:
                    try:
                        version = np.lib.format.read_magic(member)
                        read = (
                            np.lib.format.read_array_header_1_0
                            if version == (1, 0)
                            else np.lib.format.read_array_header_2_0
                        )
                        shape, _, dtype = read(member)
                    except (ValueError, OSError, SyntaxError) as exc:
                        raise DemoFormatError(f"{path}: array {name!r} has a broken header ({exc})") from None
                if dtype.hasobject:
                    raise DemoFormatError(f"{path}: {name!r} is a pickled object array; only numeric arrays are read")
                nbytes = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
                if nbytes > info.file_size:
                    raise DemoFormatError(
                        f"{path}: {name!r} declares shape {shape} ({nbytes:,} bytes) but holds {info.file_size:,}; the file is corrupt"
                    )
                total += nbytes
    except zipfile.BadZipFile:
        return
    if total > limit:
        raise DemoFormatError(
            f"{path} unpacks to {total / 2**20:,.0f} MiB, more than the {limit / 2**20:,.0f} MiB limit; "
            f"if the demos really are that large, raise {MAX_DEMO_BYTES_ENV}"
        )


def check_env_dims(obs: np.ndarray, actions: np.ndarray, env_id: str | None, source: str) -> None:
    """Refuse demos whose obs/action widths do not match ``env_id`` (BC would fail later, obscurely)."""
    if env_id is None:
        return
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as exc:
        raise DemoFormatError(f"{source}: cannot make env {env_id!r} to check the demos against it: {exc}") from exc
    try:
        obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    finally:
        env.close()
    if obs_shape is None or len(obs_shape) != 1 or act_shape is None or len(act_shape) != 1:
        raise DemoFormatError(
            f"{source}: {env_id} has non-vector spaces {obs_shape}/{act_shape}; only Box spaces are supported"
        )
    for what, arr, want in (("observations", obs, obs_shape[0]), ("actions", actions, act_shape[0])):
        if arr.shape[1] != want:
            raise DemoFormatError(
                f"{source}: {what} have {arr.shape[1]} dims but {env_id} {what} have {want}; "
                f"these demos are for another env (pass the right --env, or other demos)"
            )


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
        # BC dies on a NaN with a torch error far from its cause; say where it is instead.
        for name in ("obs", "actions", "rewards"):
            arr = getattr(self, name)
            if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
                raise DemoFormatError(f"'{name}' holds {arr.dtype} values; demos are numbers")
            # Rewards may be NaN (unknown, e.g. imported without them), never infinite.
            bad = np.isinf(arr) if name == "rewards" else ~np.isfinite(arr)
            if bad.ndim > 1:
                bad = bad.any(axis=1)
            if bad.any():
                step = int(np.argmax(bad))
                episode = int(np.searchsorted(ends, step, side="right"))
                raise DemoFormatError(
                    f"'{name}' holds {'infinite' if name == 'rewards' else 'NaN or infinite'} values at {int(bad.sum())} "
                    f"step(s) (first: step {step}, in episode {episode}); clean or re-collect the demos"
                )

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episodes(self) -> list[slice]:
        starts = np.concatenate([[0], self.episode_ends[:-1]])
        return [slice(int(s), int(e)) for s, e in zip(starts, self.episode_ends)]

    def episode_returns(self) -> np.ndarray:
        return np.array([float(np.sum(self.rewards[s])) for s in self.episodes()])

    def take_episodes(self, indices: list[int] | np.ndarray) -> Demos:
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
    def load(cls, path: str | Path) -> Demos:
        path = Path(path)
        if not path.is_file():
            raise DemoFormatError(f"demo file {path} does not exist")
        check_npz_size(path)
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as exc:  # zipfile/ValueError/OSError: all mean "not a demo npz"
            raise DemoFormatError(f"{path} is not a readable .npz demo file: {exc}") from exc
        if not hasattr(data, "files"):
            raise DemoFormatError(
                f"{path} holds a single array, not a demo .npz (obs, actions, rewards, terminals, episode_ends)"
            )
        required = ("obs", "actions", "rewards", "terminals", "episode_ends")
        missing = [k for k in required if k not in data.files]
        if missing:
            raise DemoFormatError(f"{path} lacks the demo field(s) {missing}; it holds {sorted(data.files)}")
        try:
            meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
        except json.JSONDecodeError as exc:
            raise DemoFormatError(f"{path}: 'meta' is not JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise DemoFormatError(f"{path}: 'meta' is not a JSON object")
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
    def synthetic(cls, rng: np.random.Generator, n_steps: int, **meta: Any) -> Segment:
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
    def load(cls, path: str | Path) -> Segment:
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
