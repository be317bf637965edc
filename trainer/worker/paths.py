"""Where an experiment's files go (``<data>/experiments/<id>``: an ordinary run
directory, its segments, and the clips under ``<data>/clips/<id>``), and how the worker
writes them: whole, or not at all."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.contract.layout import STATE_FILE, clip_rel, round_policy_dir, segments_dir
from trainer.files import atomic_write_bytes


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


@dataclass(frozen=True)
class ExperimentFiles:
    """One experiment's paths: its run directory ``root`` (under ``data_dir``, which clip
    and segment paths in the database are relative to)."""

    data_dir: Path
    root: Path
    experiment_id: int

    @property
    def state_path(self) -> Path:
        return self.root / STATE_FILE

    def policy_dir(self, r: int) -> Path:
        return round_policy_dir(self.root, r)

    def segments_dir(self, p: int) -> Path:
        """Policy p's clip segments (its clips are labelled in round p + 1)."""
        return segments_dir(self.root, p)

    def clip_rel(self, p: int, i: int) -> str:
        return clip_rel(self.experiment_id, p, i)
