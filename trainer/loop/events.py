"""What a run tells the world besides its files (the worker: ``trainer.worker.events``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


class RunEvents:
    """What a run tells the world besides its files (the worker: database rows)."""

    def round_done(self, r: int, row: dict[str, Any], state: dict[str, Any]) -> None:
        """Round ``r`` (0: the starting policy) is complete: its metrics row and the state."""

    def finished(self, out: Path, state: dict[str, Any]) -> None:
        """Every round is done and the policy to ship is picked (``selection.json``)."""
