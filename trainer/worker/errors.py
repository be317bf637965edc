"""Why a worker stops: it was asked to (``WorkerStopped``), another live worker holds the
experiment (``WorkerLockedError``), its lease was taken over (``LostLeaseError``), or the
disk is full (``DiskFullError``, with what to do)."""

from __future__ import annotations

import errno
from pathlib import Path


class WorkerStopped(Exception):
    """The worker was asked to stop (signal, ``max_seconds``, ``max_rounds``); the round in
    progress is redone when it starts again."""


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


def disk_full_message(exc: OSError, phase: str, data_dir: Path, state_name: str) -> str:
    """What a full disk means for the worker and what to do, for its log and its error."""
    return (
        f"the disk is full: no space left writing {exc.filename or 'under ' + str(data_dir)} ({phase}). "
        f"Nothing was lost: every stage writes to a temporary name and renames it into place, "
        f"so the last complete checkpoint and {state_name} are intact and this step "
        f"is redone when the worker starts again. Free space on the disk holding "
        f"{data_dir} (e.g. delete finished experiments' directories), then start the worker again."
    )
