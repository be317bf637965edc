"""100 labellers over HTTP against a real uvicorn while a worker process inserts clips and
pairs into the same experiment (benchmarks/bench_load.py at a small size): every
acknowledged label is exported exactly once, no pair is handed to more labellers at once
than it wants, and no 5xx / "database is locked" reaches a client."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_load  # noqa: E402
from bench_load import Handout, LoadConfig, overlapping_holders  # noqa: E402


@pytest.mark.slow
def test_100_labellers_while_the_worker_inserts(db_url, tmp_path):
    postgres = not db_url.startswith("sqlite")
    cfg = LoadConfig(
        labellers=100,
        duration=10.0,  # 5 s gave 30 labels (6/s) on one core of a slow machine: too few to mean much
        warmup=1.0,
        workers=2 if postgres else 1,  # several processes where the database allows it well
        lease_seconds=5,
        abandon=0.05,
        round_every=1.5,
    )
    result = bench_load.run(db_url, tmp_path, cfg)
    summary = {k: result[k] for k in ("labels_per_s", "acknowledged_labels", "statuses", "worker_rounds",
                                      "worker_pairs_inserted", "next_p99_ms", "submit_p99_ms")}
    print(summary)
    assert result["failures"] == [], result["failures"]
    # The run meant something: labels flowed while the worker published rounds.
    assert result["acknowledged_labels"] >= 50, summary
    assert result["worker_rounds"] >= 2 and result["worker_pairs_inserted"] > 100, summary
    assert result["exported_labels"] >= result["acknowledged_labels"]


def _h(who: int, got: float, sent: float | None, expires: float = 100.0, comp: int = 1) -> Handout:
    return Handout(who, assignment_id=who, comparison_id=comp, got=got, expires=expires, answer_sent=sent)


def test_the_holder_check_flags_a_pair_held_twice_and_nothing_else():
    # Held by 1 from t=1 until its answer at t=3; 2 got it at t=2: both held it at once.
    assert overlapping_holders([_h(1, 1, 3), _h(2, 2, 4)], {1: 1})
    # 2 got it after 1 answered (a skip frees the slot), or after 1's lease expired.
    assert not overlapping_holders([_h(1, 1, 3), _h(2, 3.5, 4)], {1: 1})
    assert not overlapping_holders([_h(1, 1, None, expires=5), _h(2, 5.2, 6)], {1: 1})
    assert not overlapping_holders([_h(1, 1, 9, expires=5), _h(2, 5.2, 6)], {1: 1})  # 1 answered late
    # The same labeller handed its own open pair again is not a second holder.
    assert not overlapping_holders([_h(1, 1, None, expires=5), _h(1, 2, 3)], {1: 1})
    # A pair that wants two labels may have two holders, not three.
    two = [_h(1, 1, 5), _h(2, 2, 5)]
    assert not overlapping_holders(two, {1: 2})
    assert overlapping_holders(two + [_h(3, 3, 5)], {1: 2})
