"""Expert demonstrations: collect an expert's demos, import demos made elsewhere, cut them.

The BC stage only needs a :class:`trainer.types.Demos`; this module is every way to get
one. The expert itself (training, checkpoints, resuming, evaluation, ``load_expert``) is
in ``trainer.experts``.
Demos always hold *raw* observations and the env's true rewards: BC saves its own
normalisation, and an importer cannot know another expert's statistics.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

# Expert training, checkpoints and loading live in trainer.experts now; re-exported so old imports keep working.
from trainer.experts import (  # noqa: F401
    ALGOS,
    ASSETS_DIR,
    BEST_META_FILE,
    DEFAULT_ALGO,
    EXPERT_META_FILE,
    HYPERPARAMS,
    MODEL_FILE,
    OFF_POLICY,
    PPO_HYPERPARAMS,
    TRAIN_LOG_FILE,
    TRAIN_STATE_FILE,
    VECNORM_FILE,
    Checkpoint,
    ExpertResult,
    IdentityObsNormalizer,
    Log,
    bundled_expert_dir,
    check_algo,
    check_settings,
    default_algo,
    default_hyperparams,
    evaluate_expert,
    evaluate_policy,
    expert_normalizes_obs,
    latest_checkpoint,
    load_expert,
    read_expert_meta,
    train_expert,
    uses_vecnormalize,
)
from trainer.experts.loading import _asset_name, _bundled_envs, _run_episodes
from trainer.types import DemoFormatError, Demos, check_env_dims, check_npz_size

# --------------------------------------------------------------------------- bundled files

DEMOS_FILE = "demos.npz"
RECIPE_FILE = "demos.toml"

Progress = Callable[[int, int, int], None]
"""Called after each collected episode with (episodes kept, episodes tried, episodes wanted)."""


@dataclass(frozen=True)
class DemoRecipe:
    """How preflab makes an env's default demos at first use, from the env's bundled
    expert, instead of shipping the file (``trainer/assets/<env>/demos.toml``): the
    arguments of :func:`collect_demos`."""

    env_id: str
    episodes: int
    action_noise: float
    seed: int
    whole_episodes: bool
    expert_dir: Path

    @classmethod
    def read(cls, path: Path, env_id: str) -> DemoRecipe:
        data = tomllib.loads(path.read_text())
        known = {"episodes", "action_noise", "seed", "whole_episodes"}
        if unknown := sorted(set(data) - known):
            raise ValueError(f"{path}: unknown keys {unknown} (known: {sorted(known)})")
        if "episodes" not in data:
            raise ValueError(f"{path}: says no number of episodes (episodes = N)")
        return cls(
            env_id=env_id,
            episodes=int(data["episodes"]),
            action_noise=float(data.get("action_noise", 0.0)),
            seed=int(data.get("seed", 0)),
            whole_episodes=bool(data.get("whole_episodes", False)),
            expert_dir=path.parent,
        )

    def cache_path(self, cache_dir: Path | None = None) -> Path:
        """Where the collected file is kept: named by the recipe and a hash of it and the
        expert's model, so that another recipe or expert makes another file."""
        digest = hashlib.sha256()
        digest.update(repr((self.env_id, self.episodes, self.action_noise, self.seed, self.whole_episodes)).encode())
        digest.update(hashlib.sha256((self.expert_dir / MODEL_FILE).read_bytes()).digest())
        name = (
            f"{_asset_name(self.env_id)}-{self.episodes}ep-noise{self.action_noise:g}-seed{self.seed}"
            f"-{digest.hexdigest()[:10]}.npz"
        )
        return (cache_dir or demos_cache_dir()) / "demos" / name

    def collect(self, out: Path, progress: Progress | None = None) -> Path:
        """Collect the demos into ``out`` unless they are there already; one process at
        a time (a lock beside the file), the file written whole or not at all."""
        from filelock import FileLock

        out.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(out) + ".lock"):
            if not out.is_file():
                demos = collect_demos(
                    self.expert_dir,
                    self.env_id,
                    self.episodes,
                    self.seed,
                    command=f"collected at first use from {RECIPE_FILE} of {self.env_id}",
                    action_noise=self.action_noise,
                    whole_episodes=self.whole_episodes,
                    progress=progress,
                )
                demos.save(out)
        return out


def demos_cache_dir() -> Path:
    """Where preflab keeps what it makes at first use: the ``cache_dir`` setting
    (``PREFLAB_CACHE_DIR``), else ``$XDG_CACHE_HOME/preflab``, else ``~/.cache/preflab``."""
    from app.settings import Settings

    if configured := Settings().cache_dir:
        return configured.expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "preflab"


def bundled_recipe(env_id: str) -> DemoRecipe | None:
    """The recipe of ``env_id``'s default demos when preflab collects them at first use."""
    path = ASSETS_DIR / _asset_name(env_id) / RECIPE_FILE
    return DemoRecipe.read(path, env_id) if path.is_file() else None


def default_demos_problem(env_id: str) -> str | None:
    """Why ``env_id`` has no default demos, with what to do (None: it has a shipped file
    or a recipe); collects nothing."""
    if (ASSETS_DIR / _asset_name(env_id) / DEMOS_FILE).is_file() or bundled_recipe(env_id) is not None:
        return None
    return (
        f"preflab bundles no demos for {env_id!r} (bundled: {_bundled_envs() or 'none'}); "
        f"collect some with `preflab demos collect --expert DIR --episodes 10 --out FILE`"
    )


def bundled_demos_path(env_id: str, progress: Progress | None = None) -> Path:
    """The default demo file for ``env_id`` (``Demos.load`` reads it): the one shipped
    with preflab, or the one its recipe makes from the bundled expert, collected now
    (``progress`` sees each episode) if it is not in the cache yet."""
    if problem := default_demos_problem(env_id):
        raise FileNotFoundError(problem)
    shipped = ASSETS_DIR / _asset_name(env_id) / DEMOS_FILE
    if shipped.is_file():
        return shipped
    recipe = bundled_recipe(env_id)
    assert recipe is not None  # default_demos_problem said one of the two is there
    path = recipe.cache_path()
    return path if path.is_file() else recipe.collect(path, progress)


# --------------------------------------------------------------------------- collecting


def collect_demos(
    expert_dir: str | Path,
    env_id: str | None = None,
    n_episodes: int = 10,
    seed: int = 0,
    deterministic: bool = True,
    command: str | None = None,
    *,
    action_noise: float = 0.0,
    whole_episodes: bool = False,
    max_tries: int | None = None,
    progress: Progress | None = None,
) -> Demos:
    """Roll the expert out for ``n_episodes`` full episodes and keep raw obs and true rewards.

    ``env_id`` defaults to the expert's own; episode ``i`` is reset with ``seed + i``.
    ``action_noise``: the env runs the expert's action plus Gaussian noise of this share
    of each action's half range, and the demos record the expert's own action (DART), so
    a clone sees states off the expert's path and what the expert does there; the rewards
    are those of the episode as run. ``whole_episodes``: keep only episodes that reach the
    time limit (the agent never fell), trying further seeds until ``n_episodes`` are kept,
    at most ``max_tries`` (default 5 × ``n_episodes``) episodes in all. ``progress`` is
    called after each episode.
    """
    meta = read_expert_meta(expert_dir)
    env_id = env_id or meta["env_id"]
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    if not 0.0 <= action_noise <= 2.0 or not np.isfinite(action_noise):
        raise ValueError(f"action_noise must be between 0 and 2 (a share of the action half range), got {action_noise}")
    tries = max_tries if max_tries is not None else 5 * n_episodes
    model, vecnorm = load_expert(expert_dir)
    returns: list[float] = []
    lengths: list[int] = []
    episodes: list[dict[str, np.ndarray]] = []
    seeds: list[int] = []
    fell = 0
    i = 0
    while len(episodes) < n_episodes:
        if whole_episodes and i >= tries:
            raise ValueError(
                f"only {len(episodes)} of {tries} episodes from seed {seed} reached the time limit (the others fell); "
                f"lower --action-noise, or ask for fewer --episodes"
            )
        ret, length, ep = _run_episodes(
            model, vecnorm, env_id, 1, seed + i, deterministic, record=True, action_noise=action_noise
        )
        if whole_episodes and bool(ep[0]["terminals"][-1]):
            fell += 1
        else:
            returns += ret
            lengths += length
            episodes += ep
            seeds.append(seed + i)
        i += 1
        if progress is not None:
            progress(len(episodes), i, n_episodes)
    demos = Demos(
        obs=np.concatenate([e["obs"] for e in episodes]).astype(np.float32),
        actions=np.concatenate([e["actions"] for e in episodes]).astype(np.float32),
        rewards=np.concatenate([e["rewards"] for e in episodes]).astype(np.float32),
        terminals=np.concatenate([e["terminals"] for e in episodes]).astype(bool),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "expert",
            "expert_dir": str(expert_dir),
            "expert_algo": meta.get("algo", "ppo"),
            "expert_timesteps": meta.get("timesteps"),
            "expert_return": {"mean": float(np.mean(returns)), "std": float(np.std(returns))},
            "expert_train_eval": meta.get("eval"),
            "seed": seed,
            "episode_seeds": seeds,
            "deterministic": deterministic,
            "action_noise": action_noise,
            "whole_episodes": whole_episodes,
            "episodes_fell_and_dropped": fell,
            "command": command if command is not None else shlex.join(sys.argv),
            "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )
    return demos


# --------------------------------------------------------------------------- importers


def _as_2d(name: str, arr: np.ndarray, source: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype == object or (not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool):
        raise DemoFormatError(
            f"{source}: '{name}' holds {arr.dtype} values, not numbers (dict/tuple spaces are not supported)"
        )
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DemoFormatError(f"{source}: '{name}' must be 2-D (steps, dims), got shape {arr.shape}")
    return arr.astype(np.float32)


def _minari_paths(path: Path) -> tuple[Path, Path | None]:
    """Locate ``main_data.hdf5`` (and ``metadata.json``) from a dataset dir, its data/ dir or the file."""
    if path.is_file():
        meta = path.parent / "metadata.json"
        return path, meta if meta.is_file() else None
    for data_dir in (path / "data", path):
        h5 = data_dir / "main_data.hdf5"
        if h5.is_file():
            meta = data_dir / "metadata.json"
            return h5, meta if meta.is_file() else None
    raise DemoFormatError(
        f"{path} is not a Minari dataset: no main_data.hdf5 in it or in {path / 'data'} "
        f"(Minari datasets live in ~/.minari/datasets/<id>/data/; only the hdf5 format is supported)"
    )


def _env_id_from_spec(spec: Any) -> str | None:
    if isinstance(spec, bytes):
        spec = spec.decode()
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except json.JSONDecodeError:
            return None
    if isinstance(spec, dict) and isinstance(spec.get("id"), str):
        return spec["id"]
    return None


def import_minari(path: str | Path, env_id: str | None = None) -> Demos:
    """Read a Minari dataset (hdf5 storage) into :class:`Demos`.

    Minari stores one group ``episode_{i}`` per episode with ``observations`` (T+1 rows:
    the final observation is kept), ``actions``, ``rewards``, ``terminations`` and
    ``truncations`` (T rows). The env id comes from ``env_spec`` in the dataset metadata
    unless ``env_id`` is given; observations are checked against that env.
    """
    import h5py

    src = Path(path)
    if not src.exists():
        raise DemoFormatError(f"Minari dataset {src} does not exist")
    h5_path, meta_path = _minari_paths(src)
    meta: dict[str, Any] = {}
    if meta_path is not None:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DemoFormatError(f"{meta_path} is not valid JSON: {exc}") from exc
        if meta.get("data_format", "hdf5") != "hdf5":
            raise DemoFormatError(f"{src} uses Minari's {meta['data_format']!r} storage; only 'hdf5' is supported")
    obs_l, act_l, rew_l, term_l, lengths = [], [], [], [], []
    try:
        with h5py.File(h5_path, "r") as f:
            if not meta:  # datasets written before Minari moved metadata to metadata.json
                meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            names = [k for k in f if k.startswith("episode_")]
            if not names:
                raise DemoFormatError(f"{h5_path} holds no 'episode_<i>' groups; it holds {sorted(f.keys())[:10]}")
            names.sort(key=lambda k: int(k.split("_", 1)[1]) if k.split("_", 1)[1].isdigit() else -1)
            for name in names:
                g = f[name]
                missing = [
                    k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in g
                ]
                if missing:
                    raise DemoFormatError(f"{h5_path}: {name} lacks {missing}; it holds {sorted(g.keys())}")
                if isinstance(g["observations"], h5py.Group) or isinstance(g["actions"], h5py.Group):
                    raise DemoFormatError(
                        f"{h5_path}: {name} has dict/tuple observations or actions; only flat Box spaces are supported"
                    )
                where = f"{h5_path}:{name}"
                obs = _as_2d("observations", g["observations"][()], where)
                act = _as_2d("actions", g["actions"][()], where)
                rew = np.asarray(g["rewards"][()], dtype=np.float32).reshape(-1)
                term = np.asarray(g["terminations"][()]).astype(bool).reshape(-1)
                n = len(act)
                if n == 0:
                    raise DemoFormatError(f"{where} has no steps")
                if len(obs) not in (n, n + 1):
                    raise DemoFormatError(
                        f"{where}: 'observations' has {len(obs)} rows; Minari episodes have one more than "
                        f"'actions' ({n} rows), so expected {n + 1}"
                    )
                if len(rew) != n or len(term) != n:
                    raise DemoFormatError(
                        f"{where}: 'rewards' ({len(rew)}) and 'terminations' ({len(term)}) must have as many rows as 'actions' ({n})"
                    )
                obs_l.append(obs[:n])
                act_l.append(act)
                rew_l.append(rew)
                term_l.append(term)
                lengths.append(n)
    except OSError as exc:
        raise DemoFormatError(f"{h5_path} is not a readable HDF5 file: {exc}") from exc
    obs_dims = {o.shape[1] for o in obs_l}
    act_dims = {a.shape[1] for a in act_l}
    if len(obs_dims) > 1 or len(act_dims) > 1:
        raise DemoFormatError(
            f"{h5_path}: episodes disagree on widths (obs {sorted(obs_dims)}, actions {sorted(act_dims)})"
        )
    env_id = env_id or _env_id_from_spec(meta.get("env_spec"))
    obs_all, act_all = np.concatenate(obs_l), np.concatenate(act_l)
    check_env_dims(obs_all, act_all, env_id, str(src))
    rewards = np.concatenate(rew_l)
    return Demos(
        obs=obs_all,
        actions=act_all,
        rewards=rewards,
        terminals=np.concatenate(term_l),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "minari",
            "source_path": str(src),
            "dataset_id": meta.get("dataset_id"),
            "expert_return": _return_stats(rewards, lengths),
            "command": shlex.join(sys.argv),
            "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )


def _return_stats(rewards: np.ndarray, lengths: list[int]) -> dict[str, float] | None:
    if np.all(np.isnan(rewards)):
        return None
    rets = [float(np.sum(r)) for r in np.split(rewards, np.cumsum(lengths)[:-1])]
    return {"mean": float(np.mean(rets)), "std": float(np.std(rets))}


def import_imitation(path: str | Path, env_id: str | None = None) -> Demos:
    """Read trajectories saved by the ``imitation`` library into :class:`Demos`.

    Two layouts: the ``.npz`` of ``imitation.data.types.save`` (up to 0.3; flat ``obs``
    with one extra final observation per trajectory, ``acts``, ``terminal`` per
    trajectory, ``indices`` = split points of ``acts``, optional ``rews``; the pickled
    ``infos`` are never loaded), and the HuggingFace ``datasets`` directory of newer
    versions (needs ``pip install datasets``). Without ``rews`` rewards are NaN. Pickle
    files are refused: loading one runs arbitrary code.
    """
    src = Path(path)
    if not src.exists():
        raise DemoFormatError(f"imitation trajectories {src} do not exist")
    trajs = _imitation_hf_trajectories(src) if src.is_dir() else _imitation_npz_trajectories(src)
    if not trajs:
        raise DemoFormatError(f"{src} holds no trajectories")
    obs_l, act_l, rew_l, term_l, lengths = [], [], [], [], []
    for i, (obs, acts, rews, terminal) in enumerate(trajs):
        where = f"{src} trajectory {i}"
        obs, acts = _as_2d("obs", obs, where), _as_2d("acts", acts, where)
        n = len(acts)
        if n == 0:
            raise DemoFormatError(f"{where} has no steps")
        if len(obs) != n + 1:
            raise DemoFormatError(f"{where}: 'obs' has {len(obs)} rows; imitation keeps len(acts)+1 = {n + 1}")
        rews = np.full(n, np.nan, np.float32) if rews is None else np.asarray(rews, np.float32).reshape(-1)
        if len(rews) != n:
            raise DemoFormatError(f"{where}: 'rews' has {len(rews)} rows, 'acts' has {n}")
        term = np.zeros(n, bool)
        term[-1] = bool(terminal)
        obs_l.append(obs[:n])
        act_l.append(acts)
        rew_l.append(rews)
        term_l.append(term)
        lengths.append(n)
    if len({o.shape[1] for o in obs_l}) > 1 or len({a.shape[1] for a in act_l}) > 1:
        raise DemoFormatError(f"{src}: trajectories disagree on observation or action widths")
    obs_all, act_all = np.concatenate(obs_l), np.concatenate(act_l)
    check_env_dims(obs_all, act_all, env_id, str(src))
    rewards = np.concatenate(rew_l)
    return Demos(
        obs=obs_all,
        actions=act_all,
        rewards=rewards,
        terminals=np.concatenate(term_l),
        episode_ends=np.cumsum(lengths).astype(np.int64),
        meta={
            "env_id": env_id,
            "source": "imitation",
            "source_path": str(src),
            "expert_return": _return_stats(rewards, lengths),
            "command": shlex.join(sys.argv),
            "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )


_Traj = tuple[np.ndarray, np.ndarray, "np.ndarray | None", bool]


def _imitation_npz_trajectories(src: Path) -> list[_Traj]:
    check_npz_size(src)
    try:
        data = np.load(src, allow_pickle=False)
    except ValueError as exc:
        raise DemoFormatError(
            f"{src} is a pickle, not an npz; preflab does not load pickles (they can run code). "
            f"Re-save the trajectories with imitation's `serialize.save` or as npz"
        ) from exc
    except Exception as exc:
        raise DemoFormatError(f"{src} is not a readable .npz file: {exc}") from exc
    if not hasattr(data, "files"):
        raise DemoFormatError(f"{src} holds a single array, not imitation's npz (obs, acts, terminal, indices)")
    missing = [k for k in ("obs", "acts", "terminal", "indices") if k not in data.files]
    if missing:
        raise DemoFormatError(
            f"{src} is not imitation's trajectory npz: it lacks {missing}; it holds {sorted(data.files)}"
        )
    try:
        obs, acts, terminal = data["obs"], data["acts"], np.asarray(data["terminal"]).reshape(-1)
        indices = np.asarray(data["indices"]).astype(np.int64).reshape(-1)
        rews = data["rews"] if "rews" in data.files else None
    except ValueError as exc:  # an object array needs pickle
        raise DemoFormatError(f"{src}: a field is a pickled object array; only numeric arrays are read") from exc
    n_traj = len(indices) + 1
    if len(terminal) != n_traj:
        raise DemoFormatError(
            f"{src}: 'terminal' has {len(terminal)} entries but 'indices' splits {n_traj} trajectories"
        )
    if np.any(np.diff(indices) <= 0) or (len(indices) and (indices[0] <= 0 or indices[-1] >= len(acts))):
        raise DemoFormatError(f"{src}: 'indices' must be increasing split points inside 'acts' (0 < i < {len(acts)})")
    if len(obs) != len(acts) + n_traj:
        raise DemoFormatError(
            f"{src}: 'obs' has {len(obs)} rows; with {len(acts)} actions in {n_traj} trajectories it needs "
            f"{len(acts) + n_traj} (one final observation per trajectory)"
        )
    if rews is not None and len(rews) != len(acts):
        raise DemoFormatError(f"{src}: 'rews' has {len(rews)} rows but 'acts' has {len(acts)}")
    obs_split = np.split(obs, indices + np.arange(1, n_traj))
    acts_split = np.split(acts, indices)
    rews_split = np.split(rews, indices) if rews is not None else [None] * n_traj
    return [(o, a, r, bool(t)) for o, a, r, t in zip(obs_split, acts_split, rews_split, terminal)]


def _imitation_hf_trajectories(src: Path) -> list[_Traj]:
    if not (src / "dataset_info.json").is_file() and not (src / "state.json").is_file():
        raise DemoFormatError(
            f"{src} is a directory but not a saved HuggingFace dataset (no dataset_info.json/state.json)"
        )
    try:
        import datasets
    except ImportError as exc:
        raise DemoFormatError(
            f"{src} is imitation's HuggingFace-datasets format; reading it needs `pip install datasets` "
            f"(or save the trajectories as npz)"
        ) from exc
    ds = datasets.load_from_disk(str(src))
    missing = [k for k in ("obs", "acts", "terminal") if k not in ds.column_names]
    if missing:
        raise DemoFormatError(f"{src} lacks the column(s) {missing}; it has {ds.column_names}")
    out: list[_Traj] = []
    for row in ds:
        rews = np.asarray(row["rews"]) if "rews" in row else None
        out.append((np.asarray(row["obs"]), np.asarray(row["acts"]), rews, bool(row["terminal"])))
    return out


# --------------------------------------------------------------------------- slicing


def slice_demos(demos: Demos, n_segments: int, segment_len: int, seed: int = 0) -> Demos:
    """``n_segments`` random windows of ``segment_len`` steps, each its own episode.

    The paper trains BC on "several segments of length 60" rather than whole episodes;
    this cuts them. Windows are drawn uniformly over all positions in episodes long
    enough to hold one, without repeating a window. ``terminals`` stay True only where
    the original episode really terminated (the last step of a window that ends one).
    """
    if n_segments <= 0 or segment_len <= 0:
        raise ValueError(f"n_segments and segment_len must be positive, got {n_segments} and {segment_len}")
    starts = [s.start + k for s in demos.episodes() for k in range(s.stop - s.start - segment_len + 1)]
    if len(starts) < n_segments:
        longest = max(s.stop - s.start for s in demos.episodes())
        raise ValueError(
            f"cannot cut {n_segments} windows of {segment_len} steps: only {len(starts)} exist "
            f"(longest episode has {longest} steps)"
        )
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(np.asarray(starts), size=n_segments, replace=False))
    idx = (chosen[:, None] + np.arange(segment_len)[None, :]).reshape(-1)
    terminals = demos.terminals[idx].copy()
    # A terminal inside a window cannot happen (terminals end episodes); keep the check cheap.
    return Demos(
        obs=demos.obs[idx],
        actions=demos.actions[idx],
        rewards=demos.rewards[idx],
        terminals=terminals,
        episode_ends=np.arange(1, n_segments + 1, dtype=np.int64) * segment_len,
        meta=dict(
            demos.meta,
            sliced={"n_segments": n_segments, "segment_len": segment_len, "seed": seed, "starts": chosen.tolist()},
        ),
    )


demos_from_segments = slice_demos
