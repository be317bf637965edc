"""Does labeller quality (app/quality.py) flag the careless labellers of a crowd, and only them?

Issue 24's target: a crowd of 10 labellers, 3 of them bad (``random``, ``left``: always
the left clip, ``flipper``: every answer backwards; trainer/teachers.py), each giving 50
labels; the bad ones flagged and none of the good ones (precision and recall ≥ 0.9 over
3 seeds). Everything goes through the product: a real uvicorn on a fresh SQLite file (or
PostgreSQL with ``--postgres``), the experiment's ``gold_rate``, pairs wanting
``--overlap`` labellers, every labeller a ``TeacherClient`` answering over REST in its own
thread, all at once, and the quality API's flags at the end.

The good seven are B-Pref teachers: 2 oracle, 2 mistake (10 % of answers flipped), stoc,
equal, skip. Clips are rows with a true return only (no video is fetched; a teacher
judges by the return, as it would by a segment's rewards): returns drawn from
N(120, 30). Gold pairs:
``--gold`` of them, the operator's known answer the higher return.

    python benchmarks/bench_crowd.py --seeds 0 1 2                  # the issue's setting
    python benchmarks/bench_crowd.py --seeds 0 1 2 --overlap 1      # no shared pairs: gold alone
    python benchmarks/bench_crowd.py --seeds 0 1 2 --json out.json  # the rows, for docs/

Prints per seed who was flagged, each kind's reliability, and precision / recall.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loadgen import fresh_postgres, machine, start_server

from preflab.serverproc import stop

GOOD = ["oracle", "oracle", "mistake", "mistake", "stoc", "equal", "skip"]
BAD = ["random", "left", "flipper"]


def _admin_token(url: str) -> str:
    from app.auth import create_labeller
    from app.db import Database, upgrade
    from app.settings import Settings

    upgrade(url)
    db = Database(Settings(), url=url)
    with db.session() as s:
        _, token = create_labeller(s, "bench-admin", role="admin")
    db.dispose()
    return token


def one_seed(url: str, seed: int, args: argparse.Namespace, workdir: Path) -> dict:
    import httpx
    import numpy as np

    from trainer.teacher_client import TeacherClient
    from trainer.teachers import make_teacher

    admin = _admin_token(url)
    proc, base = start_server(url, workdir / "data", workdir / "server.log")
    rng = np.random.default_rng(seed)
    kinds = GOOD + BAD
    n_labellers = len(kinds)
    n_ordinary = math.ceil(n_labellers * args.labels_each / args.overlap) + 20  # more than the crowd can use
    n_pairs = n_ordinary + args.gold
    try:
        headers = {"Authorization": f"Bearer {admin}"}
        with httpx.Client(base_url=f"{base}/api/v1", headers=headers, timeout=60) as c:
            exp = c.post("/experiments", json={"name": f"crowd-{seed}", "env_id": "Hopper-v5",
                                               "config": {"gold_rate": args.gold_rate}}).raise_for_status().json()["id"]
            returns = rng.normal(120.0, 30.0, size=2 * n_pairs)
            clips = [{"key": f"c{i}", "video_path": f"clips/c{i}.mp4", "n_steps": 45, "fps": 30,
                      "true_return": float(r)} for i, r in enumerate(returns)]
            made = c.post(f"/experiments/{exp}/clips", json={"clips": clips}).raise_for_status().json()["data"]
            ids = [d["id"] for d in made]
            ret = {d["id"]: d["true_return"] for d in made}
            pairs = []
            for k in range(n_pairs):
                a, b = ids[2 * k], ids[2 * k + 1]
                if k < args.gold:
                    pairs.append({"clip_a_id": a, "clip_b_id": b, "gold": {"better_clip_id": max(a, b, key=ret.get)}})
                else:
                    pairs.append({"clip_a_id": a, "clip_b_id": b, "labels_wanted": args.overlap})
            for start in range(0, len(pairs), 200):
                c.post(f"/experiments/{exp}/comparisons", json={"comparisons": pairs[start:start + 200]}).raise_for_status()
            names = [f"{kind}-{i}" for i, kind in enumerate(kinds)]
            tokens = [c.post("/labellers", json={"name": n}).raise_for_status().json()["token"] for n in names]

        clients = [
            TeacherClient(base, exp, labeller_token=tok, admin_token=admin, teacher=make_teacher(kind),
                          seed=seed * 100 + i)
            for i, (kind, tok) in enumerate(zip(kinds, tokens))
        ]
        t0 = time.monotonic()
        threads = [threading.Thread(target=cl.run, kwargs={"max_labels": args.labels_each, "poll_seconds": 0.2})
                   for cl in clients]
        for t in threads:
            t.start()
        for t in threads:
            t.join(args.timeout)
        wall = time.monotonic() - t0
        given = {n: len(cl.submitted) for n, cl in zip(names, clients)}
        for cl in clients:
            cl.close()
        with httpx.Client(base_url=f"{base}/api/v1", headers=headers, timeout=60) as c:
            q = c.get(f"/experiments/{exp}/labellers/quality").raise_for_status().json()
    finally:
        stop(proc)
    rows = {r["name"]: r for r in q["data"]}
    flagged = {n for n, r in rows.items() if r["flagged"]}
    bad = {n for n in names if n.split("-")[0] in BAD}
    hit = len(flagged & bad)
    return {
        "seed": seed,
        "flagged": sorted(flagged),
        "true_positives": hit,
        "flagged_count": len(flagged),
        "bad_count": len(bad),
        "precision": hit / len(flagged) if flagged else None,
        "recall": hit / len(bad),
        "reliability": {n: round(r["reliability"], 3) for n, r in rows.items()},
        "evidence": {n: r["gold_answered"] + r["shared_pairs"] for n, r in rows.items()},
        "labels": given,
        "alpha": q["alpha"],
        "wall_s": round(wall, 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--labels-each", type=int, default=50)
    p.add_argument("--overlap", type=int, default=2, help="labellers wanted per ordinary pair")
    p.add_argument("--gold-rate", type=float, default=0.1)
    p.add_argument("--gold", type=int, default=40, help="gold pairs the operator marked")
    p.add_argument("--postgres", action="store_true")
    p.add_argument("--timeout", type=float, default=600.0)
    p.add_argument("--json", type=Path, help="write the rows here")
    args = p.parse_args()

    results = []
    for seed in args.seeds:
        with ExitStack() as stack:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-crowd-")))
            url = stack.enter_context(fresh_postgres()) if args.postgres else f"sqlite:///{workdir / 'preflab.db'}"
            r = one_seed(url, seed, args, workdir)
        results.append(r)
        rel = ", ".join(f"{n} {v:.2f}" for n, v in sorted(r["reliability"].items(), key=lambda kv: kv[1]))
        print(f"seed {seed}: flagged {r['flagged']}; precision {r['precision']}, recall {r['recall']:.2f}; "
              f"{r['wall_s']} s\n  reliability: {rel}\n  evidence (gold + shared): {r['evidence']}")
    tp = sum(r["true_positives"] for r in results)
    fl = sum(r["flagged_count"] for r in results)
    bad = sum(r["bad_count"] for r in results)
    precision = tp / fl if fl else float("nan")
    recall = tp / bad
    print(f"over {len(results)} seeds ({args.labels_each} labels each, overlap {args.overlap}, gold_rate "
          f"{args.gold_rate}, {'PostgreSQL' if args.postgres else 'SQLite'}): precision {precision:.2f}, "
          f"recall {recall:.2f} (target >= 0.9 both)")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "args": {k: str(v) for k, v in vars(args).items()},
                                         "precision": precision, "recall": recall, "seeds": results}, indent=2))


if __name__ == "__main__":
    main()
