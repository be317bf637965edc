"""Simulated crowds for product-path cells (issue 24's learning target): several labellers
answering over REST at once, and an operator who marks some of the worker's new pairs
gold with the answer the true return gives.

A crowd is a teacher of the grid (``--teachers crowd-3bad``), on the product path only:
each member is a ``TeacherClient`` with its own labeller and B-Pref (or careless) teacher,
at the grid's pace; the experiment asks ``labels_per_pair`` labellers a pair, and its
label budget counts every usable label, whoever gave it. At the end the cell writes
``crowd.json``: each labeller's quality row (app/quality.py, through the API) and the
flags' precision and recall against the careless members.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

log = logging.getLogger("preflab.bench.crowd")

CARELESS = ("random", "left", "flipper")
"""Teachers (trainer/teachers.py) that do not look, or answer backwards: the ones to flag."""


@dataclass(frozen=True)
class Crowd:
    labellers: tuple[str, ...]
    """Each member's teacher (trainer/teachers.py)."""
    labels_per_pair: int = 2
    """Labellers asked per pair (the experiment's ``labels_per_pair``): agreement is measured on them."""
    gold_share: float = 0.1
    """Share of the worker's new pairs the operator marks gold (those whose answer is not in doubt)."""
    auto_gold_share: float = 0.0
    """The experiment's ``auto_gold_share``: gold pairs the worker makes itself (trainer/worker/gold.py)."""


GOOD = ("oracle", "oracle", "mistake", "mistake", "stoc", "equal", "skip")
CROWDS: dict[str, Crowd] = {
    "crowd-oracle": Crowd(("oracle",) * 10),
    "crowd-3bad": Crowd((*GOOD, *CARELESS)),
    # No operator: the worker's own gold pairs (an upright clip against an early fall) only.
    "crowd-3bad-worker-gold": Crowd((*GOOD, *CARELESS), gold_share=0.0, auto_gold_share=0.1),
}


def member_names(crowd: Crowd) -> list[str]:
    return [f"{i:02d}-{kind}" for i, kind in enumerate(crowd.labellers)]


class GoldOperator:
    """Marks a share of each new pair gold, the better clip by true return, where the two
    returns differ by at least a tenth of a clip's mean return (an answer not in doubt);
    only pairs nobody has answered yet, as an operator preparing a batch would."""

    def __init__(self, base_url: str, experiment_id: int, admin_token: str, rewards: Any, share: float, seed: int):
        self.http = httpx.Client(
            base_url=base_url.rstrip("/") + "/api/v1", headers={"Authorization": f"Bearer {admin_token}"}, timeout=30
        )
        self.experiment_id = experiment_id
        self.rewards = rewards  # clip id -> per-step true rewards (TeacherClient.rewards)
        self.share = share
        self.rng = np.random.default_rng([seed, 24])
        self.seen = 0  # comparisons looked at, in id order
        self.marked: list[int] = []

    def step(self) -> int:
        """Look at the pairs published since the last step; returns how many it marked."""
        page = (
            self.http.get(f"/experiments/{self.experiment_id}/comparisons", params={"offset": self.seen, "limit": 1000})
            .raise_for_status()
            .json()["data"]
        )
        marked = 0
        for pair in page:
            self.seen += 1
            if pair["is_gold"] or pair["labels_done"] > 0 or self.rng.random() >= self.share:
                continue
            a, b = float(np.sum(self.rewards(pair["clip_a_id"]))), float(np.sum(self.rewards(pair["clip_b_id"])))
            if not (np.isfinite(a) and np.isfinite(b)) or abs(a - b) < 0.1 * max(abs(a), abs(b), 1e-9):
                continue
            better = pair["clip_a_id"] if a > b else pair["clip_b_id"]
            self.http.put(
                f"/experiments/{self.experiment_id}/comparisons/{pair['id']}/gold", json={"better_clip_id": better}
            ).raise_for_status()
            self.marked.append(pair["id"])
            marked += 1
        return marked

    def run(self, stop: threading.Event, every_s: float = 2.0) -> None:
        while not stop.is_set():
            try:
                self.step()
            except httpx.HTTPError as exc:
                log.warning("gold operator: %s; retrying", exc)
            stop.wait(every_s)

    def close(self) -> None:
        self.http.close()


def gold_agreement(http: httpx.Client, experiment_id: int, rewards: Any) -> dict[str, Any]:
    """How many gold pairs the experiment has, and the share whose known answer is the
    clip with the higher true return (``rewards``: clip id -> per-step true rewards);
    pairs whose answer is equal, or whose clips' returns are equal, are not counted."""
    gold, offset = [], 0
    while True:
        page = (
            http.get(
                f"/experiments/{experiment_id}/comparisons", params={"gold_only": True, "offset": offset, "limit": 1000}
            )
            .raise_for_status()
            .json()["data"]
        )
        gold += page
        offset += len(page)
        if len(page) < 1000:
            break
    agree = []
    for pair in gold:
        better = (pair.get("gold") or {}).get("better_clip_id")
        a, b = float(np.sum(rewards(pair["clip_a_id"]))), float(np.sum(rewards(pair["clip_b_id"])))
        if better is None or a == b:
            continue
        agree.append(better == (pair["clip_a_id"] if a > b else pair["clip_b_id"]))
    return {"pairs": len(gold), "agree_true_return": float(np.mean(agree)) if agree else None}


def write_report(
    directory: Path, base_url: str, experiment_id: int, admin_token: str, crowd: Crowd, rewards: Any = None
) -> dict:
    """``crowd.json``: the quality API's rows, the flags against the careless members,
    and (given ``rewards``) how far the gold pairs' known answers agree with the true return."""
    with httpx.Client(
        base_url=base_url.rstrip("/") + "/api/v1", headers={"Authorization": f"Bearer {admin_token}"}, timeout=60
    ) as c:
        q = c.get(f"/experiments/{experiment_id}/labellers/quality").raise_for_status().json()
        gold = gold_agreement(c, experiment_id, rewards) if rewards is not None else None
    careless = {n for n in member_names(crowd) if n.split("-", 1)[1] in CARELESS}
    flagged = {row["name"] for row in q["data"] if row["flagged"]}
    hit = len(flagged & careless)
    report = {
        "labellers": q["data"],
        "alpha": q["alpha"],
        "flagged": sorted(flagged),
        "careless": sorted(careless),
        "precision": hit / len(flagged) if flagged else None,
        "recall": hit / len(careless) if careless else None,
        "gold": gold,
    }
    (directory / "crowd.json").write_text(json.dumps(report, indent=2))
    return report
