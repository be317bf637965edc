"""An experiment's labelled clips and their labels as a Minari dataset, for offline preference RL.

``preflab export --format minari`` reads the labels and their clips from the database
(``app.export.preference_rows``) and hands them here; this module writes the dataset with
Minari's own API (``minari.create_dataset_from_buffers``), so the format is Minari's by
construction, and needs ``minari`` only when it runs.

The dataset, ``<root>/<dataset id>/data/``:

- one **episode per labelled clip** (in clip id order): the clip's segment as it was
  labelled, ``observations`` (T + 1 rows: the observation each action was taken in, then
  the one after the last action), ``actions`` (T), ``rewards`` (T: the env's true reward
  as the training env paid it, 0 after a fall; zeros where the segment has none),
  ``terminations`` (all False: the training env never terminates), ``truncations``
  (True at the last step only: the segment ends there), ``infos`` (T + 1 rows:
  ``clip_id``, and ``rollout_step``, the step in the rollout episode);
- each episode's metadata (HDF5 attributes, ``dataset.storage.get_episode_metadata``):
  ``clip_id``, ``clip_key``, ``round_index``, ``segment_path``, ``rewards_known``,
  ``final_observation`` (``replayed`` or ``repeated``, below) and ``fell_at`` (the step the
  true env would have ended the episode on, where the segment holds one);
- ``preferences.jsonl`` beside Minari's ``main_data.hdf5``: one row per label (``FIELDS``),
  naming both clips and their episodes; ``target`` is the probability that the left clip
  is the better one (1, 0, 0.5, a soft target for a "slightly better" label, where
  ``strength`` says so; null for cant_tell and skip, which are kept);
- dataset metadata (``metadata.json``) gains ``preflab_*`` keys: the experiment, the
  preferences file and its row count, the schema version.

A segment stores the observation before each action, not the one after the last: that
one is worked out by setting the MuJoCo state saved before the last step and taking the
last action again (``replayed``). The replay is trusted only if replaying the step before
gives back the observation that was recorded after it; otherwise, and for segments
without a MuJoCo state, the last observation is repeated (``repeated``).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from trainer.types import Segment

SCHEMA_VERSION = 1
PREFERENCES_FILE = "preferences.jsonl"
INSTALL_HINT = "pip install 'minari>=0.5' (or pip install 'preflab[minari]')"
FIELDS = (
    "label_id",
    "comparison_id",
    "left_episode_id",
    "right_episode_id",
    "left_clip_id",
    "right_clip_id",
    "choice",
    "strength",
    "target",
    "labeller_id",
    "labeller",
    "weight",
    "labeller_flagged",
    "round_index",
    "is_gold",
    "response_ms",
    "created_at",
)
# How far a replayed step may land from the recorded observation and still be trusted:
# MuJoCo replays bit-for-bit up to the solver's warm start (seen: 5e-7 on Hopper, 6e-5 on
# Humanoid's large contact forces); a wrong state or env is off by whole units.
REPLAY_RTOL = 1e-4
REPLAY_ATOL = 1e-4
TMP_PREFIX = ".preflab-export-"  # hidden: Minari's listings skip it
CHUNK = 256  # episodes handed to Minari at a time


class MinariExportError(Exception):
    """The dataset cannot be written as asked; the message says what to do."""


@dataclass
class MinariExport:
    """What was written."""

    dataset_id: str
    path: Path  # <root>/<dataset id>
    episodes: int
    steps: int
    labels: int
    replayed: int  # episodes whose final observation was replayed
    repeated: int  # ... and repeated
    rewards_unknown: int  # episodes whose rewards are zeros (the segment had none)
    skipped_clips: list[int] = field(default_factory=list)  # missing segments left out (skip_missing)
    skipped_labels: int = 0


def require_minari() -> Any:
    """The ``minari`` module, or a MinariExportError saying how to install it."""
    try:
        import minari
    except ImportError:
        raise MinariExportError(f"Exporting a Minari dataset needs the minari package: {INSTALL_HINT}") from None
    return minari


def default_dataset_id(experiment_name: str, experiment_id: int) -> str:
    """``preflab/<experiment name>/prefs-v0``; characters Minari's ids do not take become ``_``."""
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", experiment_name).strip("_-")
    return f"preflab/{name or f'experiment-{experiment_id}'}/prefs-v0"


def datasets_root(out: Path | None) -> Path:
    """Where datasets go: ``out``, else Minari's own (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)."""
    if out is not None:
        return Path(out)
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def write_minari_dataset(
    *,
    experiment: Mapping[str, Any],
    labels: Sequence[Mapping[str, Any]],
    clips: Sequence[Mapping[str, Any]],
    data_dir: Path,
    root: Path,
    dataset_id: str,
    force: bool = False,
    skip_missing: bool = False,
) -> MinariExport:
    """Write ``labels`` and the segments of ``clips`` (``app.export.preference_rows``) as the
    Minari dataset ``dataset_id`` under ``root``.

    :param experiment: ``id``, ``name``, ``env_id``.
    :param force: replace a dataset of that id already there (only a Minari dataset).
    :param skip_missing: leave out clips whose segment file is missing, and the labels on
        them, instead of refusing.
    """
    minari = require_minari()
    namespace = _namespace_of(dataset_id)
    if not labels:
        raise MinariExportError(f"Experiment {experiment['name']!r} has no labels (as filtered): nothing to export.")
    n_labels = len(labels)
    labels, segments, missing = _with_segments(labels, clips, data_dir, skip_missing)
    target = root / dataset_id
    if target.exists() and not force:
        raise MinariExportError(
            f"{target} exists: pass --force to replace it, or another --dataset-id (e.g. a higher -vN)."
        )
    if target.exists() and not (target / "data" / "metadata.json").is_file():
        raise MinariExportError(f"{target} exists and is not a Minari dataset; move it away first.")

    by_id = {int(c["clip_id"]): c for c in clips}
    builder = _EpisodeBuilder(str(experiment["env_id"]))
    root.mkdir(parents=True, exist_ok=True)
    tmp_root = root / f"{TMP_PREFIX}{secrets.token_hex(6)}"
    try:
        episodes = (builder.episode(by_id[cid], path) for cid, path in sorted(segments.items()))
        with _minari_root(tmp_root):
            metas, steps = _create(minari, dataset_id, experiment, episodes, labels)
        _move_into_place(tmp_root, root, dataset_id, namespace)
    finally:
        builder.close()
        shutil.rmtree(tmp_root, ignore_errors=True)
    return MinariExport(
        dataset_id=dataset_id,
        path=target,
        episodes=len(metas),
        steps=steps,
        labels=len(labels),
        replayed=sum(m["final_observation"] == "replayed" for m in metas),
        repeated=sum(m["final_observation"] == "repeated" for m in metas),
        rewards_unknown=sum(not m["rewards_known"] for m in metas),
        skipped_clips=sorted(missing),
        skipped_labels=n_labels - len(labels),
    )


def _namespace_of(dataset_id: str) -> str | None:
    """The namespace of a valid Minari dataset id (``NAMESPACE/NAME-vN``), else a MinariExportError."""
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        return parse_dataset_id(dataset_id)[0]
    except (ValueError, TypeError):  # TypeError: no -vN
        raise MinariExportError(
            f"{dataset_id!r} is not a Minari dataset id: use NAMESPACE/NAME-vN, letters, digits, - and _ "
            "(e.g. preflab/hop/prefs-v0)"
        ) from None


def _with_segments(
    labels: Sequence[Mapping[str, Any]], clips: Sequence[Mapping[str, Any]], data_dir: Path, skip_missing: bool
) -> tuple[Sequence[Mapping[str, Any]], dict[int, Path], dict[int, str]]:
    """(the labels to export, clip id -> segment file, clip id -> why its segment is missing):
    refused if any is missing, unless ``skip_missing``, which drops the labels on those clips."""
    segments, missing = _find_segments(clips, data_dir)
    if not missing:
        return labels, segments, missing
    if not skip_missing:
        listed = "; ".join(f"clip {cid}: {why}" for cid, why in sorted(missing.items())[:20])
        more = f" (and {len(missing) - 20} more)" if len(missing) > 20 else ""
        raise MinariExportError(
            f"{len(missing)} labelled clip(s) have no segment file under {data_dir}: {listed}{more}. "
            "Point PREFLAB_DATA_DIR at the data dir the worker wrote, or pass --skip-missing to "
            "leave those clips and their labels out."
        )
    kept = [r for r in labels if r["left_clip_id"] in segments and r["right_clip_id"] in segments]
    if not kept:
        raise MinariExportError("Every label names a clip whose segment is missing: nothing to export.")
    used = {c for r in kept for c in (r["left_clip_id"], r["right_clip_id"])}
    return kept, {cid: path for cid, path in segments.items() if cid in used}, missing


def _create(
    minari: Any,
    dataset_id: str,
    experiment: Mapping[str, Any],
    episodes: Iterator[tuple[Any, dict[str, Any]]],
    labels: Sequence[Mapping[str, Any]],
) -> tuple[list[dict[str, Any]], int]:
    """The dataset through Minari's own API, under ``MINARI_DATASETS_PATH``, ``CHUNK``
    episodes at a time (a big experiment's segments never all in memory), then the preference
    table beside it and preflab's metadata. Returns the episodes' metadata and the step count."""
    env_id = str(experiment["env_id"])
    metas: list[dict[str, Any]] = []
    dataset = None
    while chunk := list(islice(episodes, CHUNK)):
        buffers = [buffer for buffer, _ in chunk]
        metas += [meta for _, meta in chunk]
        if dataset is not None:
            dataset.storage.update_episodes(buffers)
            continue
        with warnings.catch_warnings():
            # Advice for publishing (no author, no code link): not ours to invent.
            warnings.simplefilter("ignore", UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env_id,
                eval_env=env_id,
                algorithm_name="preflab: BC-initialised PPO fine-tuned on a learned reward, clips labelled by people",
                description=_description(experiment, labels),
                data_format="hdf5",
            )
    assert dataset is not None  # labels name at least one clip
    episode_of = {int(m["clip_id"]): i for i, m in enumerate(metas)}
    _write_preferences(Path(dataset.storage.data_path) / PREFERENCES_FILE, labels, episode_of)
    dataset.storage.update_episode_metadata(metas)  # also counts the preference file in dataset_size
    dataset.storage.update_metadata(
        {
            "preflab_schema_version": SCHEMA_VERSION,
            "preflab_experiment_id": int(experiment["id"]),
            "preflab_experiment_name": str(experiment["name"]),
            "preflab_preferences_file": PREFERENCES_FILE,
            "preflab_preferences": len(labels),
        }
    )
    return metas, int(dataset.storage.total_steps)


def _find_segments(clips: Sequence[Mapping[str, Any]], data_dir: Path) -> tuple[dict[int, Path], dict[int, str]]:
    """(clip id -> segment file) for the clips whose file is there, (clip id -> why not) for the rest."""
    base = Path(data_dir).resolve()
    found: dict[int, Path] = {}
    missing: dict[int, str] = {}
    for clip in clips:
        cid, rel = int(clip["clip_id"]), clip.get("segment_path")
        if not rel:
            missing[cid] = "no segment recorded for it"
            continue
        path = (base / rel).resolve()
        if not path.is_relative_to(base):
            missing[cid] = f"{rel} is outside the data dir"
        elif not path.is_file():
            missing[cid] = f"{rel} not found"
        else:
            found[cid] = path
    return found, missing


class _EpisodeBuilder:
    """Segments to Minari episode buffers, with one env to check shapes against and replay in."""

    def __init__(self, env_id: str) -> None:
        from trainer.envs import make_env

        self.env_id = env_id
        try:
            self.env = make_env(env_id, terminate_when_unhealthy=False)
        except Exception as exc:
            raise MinariExportError(f"Cannot make the experiment's env {env_id!r}: {exc}") from exc
        self.env.reset(seed=0)
        self.obs_shape = self.env.observation_space.shape
        self.act_shape = self.env.action_space.shape

    def close(self) -> None:
        self.env.close()

    def episode(self, clip: Mapping[str, Any], path: Path) -> tuple[Any, dict[str, Any]]:
        """One clip's segment as a Minari episode buffer, and the episode's metadata."""
        from minari.data_collector import EpisodeBuffer

        cid = int(clip["clip_id"])
        try:
            seg = Segment.load(path)
        except Exception as exc:  # any unreadable file is reported the same way
            raise MinariExportError(f"clip {cid}: {path} is not a readable segment file ({exc})") from exc
        self._check(cid, path, seg)
        final, how = self._final_observation(seg)
        rewards = seg.true_rewards.astype(np.float32)
        known = bool(np.isfinite(rewards).all())
        if not known:
            rewards = np.zeros_like(rewards)
        n = seg.n_steps
        start = int(seg.meta.get("start_step", seg.meta.get("start", 0)) or 0)
        buffer = EpisodeBuffer(
            observations=np.concatenate([seg.obs, final[None]]).astype(seg.obs.dtype),
            actions=seg.actions,
            rewards=rewards,
            terminations=np.zeros(n, dtype=bool),
            truncations=np.arange(n) == n - 1,
            infos={"clip_id": np.full(n + 1, cid, dtype=np.int64), "rollout_step": start + np.arange(n + 1)},
        )
        meta: dict[str, Any] = {
            "clip_id": cid,
            "clip_key": str(clip["key"]),
            "segment_path": str(clip["segment_path"]),
            "rewards_known": known,
            "final_observation": how,
        }
        if clip.get("round_index") is not None:
            meta["round_index"] = int(clip["round_index"])
        if seg.meta.get("fell_at") is not None:
            meta["fell_at"] = int(seg.meta["fell_at"])
        return buffer, meta

    def _check(self, cid: int, path: Path, seg: Segment) -> None:
        if seg.env_id != self.env_id:
            raise MinariExportError(
                f"clip {cid}: {path} is a segment of {seg.env_id}, but the experiment's env is {self.env_id}"
            )
        if seg.n_steps == 0 or len(seg.obs) != seg.n_steps:
            raise MinariExportError(
                f"clip {cid}: {path} has {len(seg.obs)} observations for {seg.n_steps} actions; a segment has one per action"
            )
        if seg.obs.shape[1:] != self.obs_shape or seg.actions.shape[1:] != self.act_shape:
            raise MinariExportError(
                f"clip {cid}: {path} has observations {seg.obs.shape[1:]} and actions {seg.actions.shape[1:]}, "
                f"{self.env_id} has {self.obs_shape} and {self.act_shape}"
            )

    def _final_observation(self, seg: Segment) -> tuple[np.ndarray, str]:
        """The observation after the last action: replayed from the saved MuJoCo state when a
        replay of the step before reproduces what was recorded, else the last one repeated."""
        env = self.env.unwrapped
        n = seg.n_steps
        model = getattr(env, "model", None)
        has_state = model is not None and seg.qpos.shape == (n, model.nq) and seg.qvel.shape == (n, model.nv)
        if n < 2 or not has_state or not hasattr(env, "set_state"):
            return seg.obs[-1], "repeated"
        try:
            if not np.allclose(self._replay(seg, n - 2), seg.obs[-1], rtol=REPLAY_RTOL, atol=REPLAY_ATOL):
                return seg.obs[-1], "repeated"
            return self._replay(seg, n - 1).astype(seg.obs.dtype), "replayed"
        except Exception:  # noqa: BLE001 - a state MuJoCo refuses: fall back, as for no state
            return seg.obs[-1], "repeated"

    def _replay(self, seg: Segment, k: int) -> np.ndarray:
        env: Any = self.env.unwrapped  # the bare MuJoCo env: no time limit, no wrapper to count steps
        env.set_state(seg.qpos[k], seg.qvel[k])
        obs, *_ = env.step(seg.actions[k])
        return np.asarray(obs)


def _write_preferences(path: Path, labels: Sequence[Mapping[str, Any]], episode_of: Mapping[int, int]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for r in labels:
            row = {k: r.get(k) for k in FIELDS}
            row["left_episode_id"] = episode_of[int(r["left_clip_id"])]
            row["right_episode_id"] = episode_of[int(r["right_clip_id"])]
            f.write(json.dumps(row, separators=(",", ":")) + "\n")


def _description(experiment: Mapping[str, Any], labels: Sequence[Mapping[str, Any]]) -> str:
    return (
        f"Preference labels of preflab experiment {experiment['name']!r} on {experiment['env_id']}: "
        "one episode per labelled clip (a segment of a rollout in the training env: "
        f"termination off, the true reward 0 after a fall), and {len(labels)} labels in {PREFERENCES_FILE} "
        "beside this file (target = P(left clip better): 1, 0, 0.5, a soft one for slightly better, "
        "null for cant_tell and skip)."
    )


@contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Minari writes under ``MINARI_DATASETS_PATH``, read at each call: point it at ``path`` meanwhile."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _move_into_place(tmp_root: Path, root: Path, dataset_id: str, namespace: str | None) -> None:
    """Rename the finished dataset from ``tmp_root`` into ``root`` (one rename on one file
    system: a reader never sees half a dataset), the one it replaces out of the way first,
    and give its namespaces Minari's metadata file where they lack one."""
    from minari.namespace import NAMESPACE_METADATA_FILENAME

    target = root / dataset_id
    target.parent.mkdir(parents=True, exist_ok=True)
    replaced = tmp_root / "replaced"
    if target.exists():
        target.rename(replaced)
    try:
        (tmp_root / dataset_id).rename(target)
    except OSError:
        if replaced.exists():
            replaced.rename(target)
        raise
    parts = namespace.split("/") if namespace else []
    for i in range(1, len(parts) + 1):
        here = root.joinpath(*parts[:i]) / NAMESPACE_METADATA_FILENAME
        if not here.exists():
            made = tmp_root.joinpath(*parts[:i]) / NAMESPACE_METADATA_FILENAME
            here.write_text(made.read_text() if made.exists() else "{}")
