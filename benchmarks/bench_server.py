"""Server throughput: simulated labellers doing next + submit against a real uvicorn on SQLite.

    .venv/bin/python benchmarks/bench_server.py --labellers 50 --duration 20

Starts uvicorn in a subprocess (like tests/conftest.py's start_server) on a fresh SQLite
file, seeds one experiment with many single-label pairs, then runs N concurrent
labellers (asyncio + httpx.AsyncClient, one connection each) that loop
``GET /experiments/{id}/next`` -> ``POST /labels`` for a fixed time. Reports labels/s,
p50/p99 latency of each call, and checks that the database holds exactly as many labels
as the server acknowledged with 201. The load generator shares the machine's cores with
the server, so the numbers are a floor for a server with the machine to itself.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loadgen import calibrate, client_cpu, cpu_seconds, machine, pct, start_server  # noqa: E402

from preflab.serverproc import stop  # noqa: E402


def seed(url: str, n_pairs: int, n_labellers: int) -> tuple[int, list[str]]:
    """Experiment, 2 clips per pair, ``n_pairs`` comparisons with random priorities, labellers."""
    from sqlalchemy import insert

    from app.auth import create_labeller
    from app.db import Database, upgrade
    from app.models import Clip, Comparison, Experiment, utcnow
    from app.settings import Settings

    upgrade(url)
    db = Database(Settings(), url=url)
    rng = random.Random(0)
    now = utcnow()
    with db.session() as s:
        exp = Experiment(name="bench", env_id="Hopper-v5", description="Hop forward.")
        s.add(exp)
        s.flush()
        s.execute(
            insert(Clip),
            [dict(experiment_id=exp.id, key=f"c{i}", video_path=f"clips/c{i}.mp4", n_steps=45, fps=30.0, info={},
                  created_at=now) for i in range(2 * n_pairs)],
        )
        first = s.scalar(Clip.__table__.select().with_only_columns(Clip.id).order_by(Clip.id).limit(1))
        s.execute(
            insert(Comparison),
            [dict(experiment_id=exp.id, clip_a_id=first + 2 * i, clip_b_id=first + 2 * i + 1,
                  priority=float(rng.randint(0, 9)), labels_wanted=1, labels_done=0, needs_labels=True,
                  is_gold=False, created_at=now) for i in range(n_pairs)],
        )
        tokens = [create_labeller(s, f"bench-{i}")[1] for i in range(n_labellers)]
        exp_id = exp.id
    db.dispose()
    return exp_id, tokens


async def labeller(base: str, token: str, exp_id: int, stop_at: float, record_after: float, stats: dict) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=30) as c:
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            r = await c.get(f"/api/v1/experiments/{exp_id}/next")
            t1 = time.perf_counter()
            recording = t0 >= record_after
            if r.status_code != 200:
                stats["errors"].append(("next", r.status_code, r.text[:200]))
                continue
            a = r.json()["assignment"]
            if recording:
                stats["next"].append(t1 - t0)
            if a is None:
                stats["empty"] += 1
                await asyncio.sleep(0.05)
                continue
            choice = random.choice(("left", "right", "left", "right", "equal", "skip"))
            t2 = time.perf_counter()
            r = await c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice, "response_ms": 900})
            t3 = time.perf_counter()
            if r.status_code == 201:
                stats["created"] += 1
                if recording:
                    stats["submit"].append(t3 - t2)
                    stats["recorded_labels"] += 1
            else:
                stats["errors"].append(("submit", r.status_code, r.text[:200]))


async def run_load(base: str, tokens: list[str], exp_id: int, duration: float, warmup: float) -> dict:
    stats: dict = {"next": [], "submit": [], "errors": [], "created": 0, "recorded_labels": 0, "empty": 0}
    start = time.perf_counter()
    record_after = start + warmup
    stop_at = record_after + duration
    await asyncio.gather(*(labeller(base, t, exp_id, stop_at, record_after, stats) for t in tokens))
    stats["window_s"] = time.perf_counter() - record_after
    return stats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--labellers", type=int, default=50)
    p.add_argument("--duration", type=float, default=20.0, help="Measured seconds (after warm-up).")
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--pairs", type=int, default=30_000)
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes.")
    p.add_argument("--json", type=Path, help="Also write the results here.")
    args = p.parse_args()

    calib_before = calibrate()
    tmp = Path(tempfile.mkdtemp(prefix="preflab-bench-"))
    url = f"sqlite:///{tmp / 'preflab.db'}"
    t = time.perf_counter()
    exp_id, tokens = seed(url, args.pairs, args.labellers)
    print(f"seeded {args.pairs} pairs, {args.labellers} labellers in {time.perf_counter() - t:.1f} s ({tmp})")
    proc, base = start_server(url, tmp / "data", tmp / "uvicorn.log", args.workers)
    try:
        server_cpu0, client_cpu0 = cpu_seconds(proc.pid), client_cpu()
        stats = asyncio.run(run_load(base, tokens, exp_id, args.duration, args.warmup))
        server_cpu, used_client = cpu_seconds(proc.pid) - server_cpu0, client_cpu() - client_cpu0
    finally:
        stop(proc, grace_s=10)

    import sqlite3

    with sqlite3.connect(tmp / "preflab.db") as conn:
        stored = conn.execute("SELECT count(*) FROM label").fetchone()[0]
        counted = conn.execute("SELECT coalesce(sum(labels_done), 0) FROM comparison").fetchone()[0]
        non_skip = conn.execute("SELECT count(*) FROM label WHERE choice <> 'skip'").fetchone()[0]
        doubled = conn.execute(
            "SELECT count(*) FROM (SELECT comparison_id FROM label WHERE choice <> 'skip' GROUP BY comparison_id HAVING count(*) > 1)"
        ).fetchone()[0]
    result = {
        "date": dt.date.today().isoformat(),
        "machine": machine(),
        "labellers": args.labellers,
        "workers": args.workers,
        "pairs": args.pairs,
        "measured_s": round(stats["window_s"], 2),
        "labels_per_s": round(stats["recorded_labels"] / stats["window_s"], 1),
        "next_p50_ms": round(pct(stats["next"], 0.50), 2),
        "next_p99_ms": round(pct(stats["next"], 0.99), 2),
        "submit_p50_ms": round(pct(stats["submit"], 0.50), 2),
        "submit_p99_ms": round(pct(stats["submit"], 0.99), 2),
        "submitted_201": stats["created"],
        "stored_labels": stored,
        "stored_equals_submitted": stored == stats["created"],
        "labels_done_consistent": counted == non_skip,
        "pairs_answered_twice": doubled,
        "server_cpu_s": round(server_cpu, 2),
        "loadgen_cpu_s": round(used_client, 2),
        "load_average_1m_at_end": round(os.getloadavg()[0], 2),
        "server_cpu_ms_per_label": round(1000 * server_cpu / max(1, stats["created"]), 2),
        "loadgen_cpu_ms_per_label": round(1000 * used_client / max(1, stats["created"]), 2),
        "python_1M_loop_ms_before": round(calib_before, 1),
        "python_1M_loop_ms_after": round(calibrate(), 1),
        "errors": len(stats["errors"]),
        "empty_queue_answers": stats["empty"],
    }
    print(json.dumps(result, indent=2))
    if stats["errors"]:
        print("first errors:", stats["errors"][:5])
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    ok = result["stored_equals_submitted"] and result["labels_done_consistent"] and not doubled and not stats["errors"]
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
