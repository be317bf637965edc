"""A synthetic labeller over HTTP: a B-Pref teacher answering through the same REST API a
browser uses (``preflab teach``, ``preflab up --teacher oracle``).

It signs in as an ordinary labeller to get and answer pairs, and reads the clips' true
rewards with an admin token (the labeller API never reveals them) plus, where the data
dir is on this machine, the per-step rewards of each segment file (the myopic teacher
needs them).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from trainer.teachers import Teacher, make_teacher
from trainer.types import Segment

log = logging.getLogger("preflab.teacher")


class TeacherClient:
    def __init__(
        self,
        base_url: str,
        experiment_id: int,
        *,
        labeller_token: str,
        admin_token: str,
        teacher: Teacher | str = "oracle",
        data_dir: str | Path | None = None,
        seed: int = 0,
        think_seconds: float = 0.0,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.experiment_id = experiment_id
        self.teacher = make_teacher(teacher) if isinstance(teacher, str) else teacher
        self.data_dir = Path(data_dir) if data_dir else None
        self.rng = np.random.default_rng(seed)
        self.think_seconds = think_seconds
        self.http = httpx.Client(base_url=self.base_url + "/api/v1", timeout=30)
        self.labeller_headers = {"Authorization": f"Bearer {labeller_token}"}
        self.admin_headers = {"Authorization": f"Bearer {admin_token}"}
        self._rewards: dict[int, np.ndarray] = {}
        self.submitted: list[dict[str, Any]] = []  # every acknowledged label (the server's reply)

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------ clip rewards
    def _refresh_clips(self) -> None:
        offset = 0
        while True:
            resp = self.http.get(
                f"/experiments/{self.experiment_id}/clips",
                params={"offset": offset, "limit": 500},
                headers=self.admin_headers,
            )
            resp.raise_for_status()
            page = resp.json()["data"]
            for clip in page:
                if clip["id"] not in self._rewards:
                    self._rewards[clip["id"]] = self._clip_rewards(clip)
            if len(page) < 500:
                return
            offset += len(page)

    def _clip_rewards(self, clip: dict[str, Any]) -> np.ndarray:
        if self.data_dir is not None and clip.get("segment_path"):
            path = self.data_dir / clip["segment_path"]
            if path.exists():
                return Segment.load(path).true_rewards.astype(np.float64)
        if clip.get("true_return") is None:
            return np.array([np.nan])
        return np.array([float(clip["true_return"])])

    def rewards(self, clip_id: int) -> np.ndarray:
        if clip_id not in self._rewards:
            self._refresh_clips()
        return self._rewards.get(clip_id, np.array([np.nan]))

    # ------------------------------------------------------------------ labelling
    def answer_one(self) -> dict[str, Any] | None:
        """Answer the next pair; None when the queue is empty."""
        resp = self.http.get(f"/experiments/{self.experiment_id}/next", headers=self.labeller_headers)
        resp.raise_for_status()
        assignment = resp.json().get("assignment")
        if assignment is None:
            return None
        left = self.rewards(assignment["left"]["clip_id"])
        right = self.rewards(assignment["right"]["clip_id"])
        if np.isnan(left).any() or np.isnan(right).any():
            choice = "cant_tell"  # a clip without a true reward: nothing to judge by
        else:
            known = [float(r.sum()) for r in self._rewards.values() if not np.isnan(r).any()]
            self.teacher.set_margin(float(np.mean(known)) if known else 1.0)
            choice = self.teacher.label(left, right, self.rng)
        if self.think_seconds:
            time.sleep(self.think_seconds)
        body = {"assignment_id": assignment["assignment_id"], "choice": choice, "response_ms": 0}
        for attempt in range(5):
            try:
                resp = self.http.post("/labels", json=body, headers=self.labeller_headers)
                break
            except httpx.TransportError:
                time.sleep(0.5 * (attempt + 1))  # the submission is idempotent: resend
        else:
            raise RuntimeError("the server did not answer five submissions in a row")
        if resp.status_code in (200, 201):
            self.submitted.append(resp.json())
            return resp.json()
        if resp.status_code == 410:  # the lease ran out; ask again
            return {}
        resp.raise_for_status()
        return None

    def run(
        self, stop: threading.Event | None = None, *, max_labels: int | None = None, poll_seconds: float = 1.0
    ) -> int:
        """Label until stopped or ``max_labels`` answered; sleeps while the queue is empty."""
        stop = stop or threading.Event()
        while not stop.is_set():
            if max_labels is not None and len(self.submitted) >= max_labels:
                break
            try:
                label = self.answer_one()
            except httpx.HTTPError as exc:
                log.warning("teacher: %s; retrying", exc)
                stop.wait(poll_seconds)
                continue
            if label is None:
                stop.wait(poll_seconds)
        return len(self.submitted)
