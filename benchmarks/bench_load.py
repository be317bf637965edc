"""Load with the worker inserting (issue 6): many labellers over HTTP while a worker
process adds clips and pairs to the same experiment, then checks that nothing went wrong.

    .venv/bin/python benchmarks/bench_load.py --db sqlite --labellers 100 --duration 20
    .venv/bin/python benchmarks/bench_load.py --db postgres --workers 2

Starts a real uvicorn (``--workers`` processes) on a fresh SQLite file or a fresh
PostgreSQL database (created on 127.0.0.1:5432, dropped afterwards). A separate
"worker" process inserts clips and pairs throughout, through the trainer worker's own
code path (``trainer.worker.ExperimentWorker``: ``clips.round_row`` → ``clips.insert_clips`` →
``pairs.publish_pairs``, which also retires the previous rounds' unstarted pairs, and
``heartbeat``): a new round of clips every ``--round-every`` seconds, and between rounds
the queue topped up from the current round's clips. Clip rows point at hard links of
one small MP4 written once; segments are small random arrays (nothing is rendered).

N labellers (asyncio + httpx.AsyncClient, one connection each, as bench_server.py) loop
``GET /experiments/{id}/next`` → ``POST /labels`` (random choice, skip included) for a
fixed time. A few of them (``--abandon``) sit on a pair past its lease and answer late.
The leases are short (``--lease-seconds``) so that pairs do expire and move on.

Checks (the script exits non-zero if one fails):

1. every acknowledged (2xx) label is in ``GET /api/v1/labels/export`` exactly once, with
   its comparison, labeller and choice, and no pair has more answers than it wants;
2. no labeller was handed a pair while other labellers held all its slots: each
   handout is held from the moment its response arrived until the answer was sent or
   the lease's ``expires_at``; more distinct holders of a pair at once than its
   ``labels_wanted`` is a failure;
3. no 5xx, no transport error and no "database is locked" reached a client (nor the
   worker); a 410 is accepted only for an answer that arrived after its lease expired.

It reports labels/s (acknowledged new labels in the measured window, after a warm-up)
and p50/p99 latency of both calls. The load generator and the worker share the
machine's cores with the server.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import datetime as dt
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loadgen import (  # noqa: E402
    ROOT,
    calibrate,
    client_cpu,
    cpu_seconds,
    fresh_postgres,
    machine,
    pct,
    start_server,
)

from preflab.serverproc import stop  # noqa: E402

CHOICES = ("left", "right", "left", "right", "equal", "skip")
SEG_STEPS = 45


@dataclass
class LoadConfig:
    labellers: int = 100
    duration: float = 20.0
    """Measured seconds, after the warm-up."""
    warmup: float = 2.0
    workers: int = 1
    """uvicorn worker processes."""
    lease_seconds: int = 5
    abandon: float = 0.01
    """Chance that a labeller sits on a pair past its lease, then answers it late."""
    seed_clips: int = 60
    """Round 0, published before the load starts."""
    clips_per_round: int = 40
    pairs_per_round: int = 200
    """Pairs each publish (a new round, a top-up) asks ``publish_pairs`` for; the backlog
    bound decides how many go in. A load knob, not a worker setting (a real round asks
    for the pairs its labels need)."""
    max_backlog: int = 400
    """The worker's cap on open pairs (``LearningSettings.max_backlog``)."""
    round_every: float = 2.0
    topup_every: float = 0.25


# --------------------------------------------------------------------------- the worker side
def _fake_segment(rng: Any, r: int, i: int) -> Any:
    from trainer.types import Segment

    return Segment.synthetic(rng, SEG_STEPS, round=r, start=i * SEG_STEPS)


def publish_round(worker: Any, r: int, n_clips: int, n_pairs: int, mp4: Path) -> tuple[int, list[int], list[Any], int]:
    """What the worker's publish stage does, minus the rollout and rendering:
    segments on disk, clip rows (idempotent by key), then pairs. Returns
    (round id, clip ids, segments, pairs added)."""
    import numpy as np

    rng = np.random.default_rng([r, 7])
    seg_dir = worker.files.segments_dir(r)
    seg_dir.mkdir(parents=True, exist_ok=True)
    files, segments = [], []
    for i in range(n_clips):
        seg = _fake_segment(rng, r, i)
        files.append(seg.save(seg_dir / f"r{r:03d}_{i:03d}.npz"))
        segments.append(seg)
        video = worker.files.data_dir / worker.files.clip_rel(r, i)
        video.parent.mkdir(parents=True, exist_ok=True)
        if not video.exists():
            os.link(mp4, video)
    round_id = worker.clips.round_row(r)
    clip_ids = worker.clips.insert_clips(r, round_id, files, segments)
    added = worker.pairs.publish_pairs(r, round_id, clip_ids, segments, n_pairs, model=None)  # uniform
    return round_id, clip_ids, segments, added


def _worker_for(url: str, data_dir: Path, experiment_id: int) -> Any:
    from app.db import Database
    from app.settings import Settings
    from trainer.worker import ExperimentWorker

    db = Database(Settings(data_dir=data_dir), url=url)
    return ExperimentWorker(db, experiment_id, data_dir=data_dir, worker_id="bench-load-worker")


def inserter_main(spec_path: Path) -> None:
    """The worker process: publish rounds and top the queue up until the stop file appears."""
    import torch

    torch.set_num_threads(1)
    spec = json.loads(spec_path.read_text())
    cfg = LoadConfig(**spec["config"])
    run_dir = Path(spec["run_dir"])
    w = _worker_for(spec["url"], Path(spec["data_dir"]), spec["experiment_id"])
    w.lease.acquire()
    # Round 0 was published before the load; continue from its clips.
    from sqlalchemy import select

    from app.models import Clip

    r = 0
    round_id = w.clips.round_row(0)
    with w.db.read_session() as s:
        clip_ids = list(s.scalars(select(Clip.id).where(Clip.round_id == round_id).order_by(Clip.key)))
    from trainer.types import Segment

    segments = [Segment.load(f) for f in sorted(w.files.segments_dir(0).glob("*.npz"))]  # clip-key order
    out: dict[str, Any] = {"rounds": 1, "clips": len(clip_ids), "pairs": 0, "round_s": [], "topup_s": [], "errors": []}
    (run_dir / "worker.ready").write_text("ready\n")
    next_round = time.monotonic() + cfg.round_every
    last_beat = 0.0
    while not (run_dir / "worker.stop").exists():
        t0 = time.perf_counter()
        try:
            if time.monotonic() >= next_round:
                r += 1
                round_id, clip_ids, segments, added = publish_round(w, r, cfg.clips_per_round, cfg.pairs_per_round, Path(spec["mp4"]))
                out["round_s"].append(time.perf_counter() - t0)
                out["rounds"] += 1
                out["clips"] += len(clip_ids)
                next_round = time.monotonic() + cfg.round_every
            else:
                added = w.pairs.publish_pairs(r, round_id, clip_ids, segments, cfg.pairs_per_round, model=None)
                out["topup_s"].append(time.perf_counter() - t0)
            out["pairs"] += added
            if time.monotonic() - last_beat > 1.0:
                w.heartbeat()
                last_beat = time.monotonic()
        except Exception as exc:  # reported as a failure by the parent
            out["errors"].append(f"{type(exc).__name__}: {str(exc)[:300]}")
        pause = time.monotonic() + cfg.topup_every
        while time.monotonic() < pause and not (run_dir / "worker.stop").exists():
            time.sleep(0.05)
    w.lease.release()
    w.db.dispose()
    (run_dir / "worker.json").write_text(json.dumps(out))


def _start_inserter(url: str, data_dir: Path, run_dir: Path, experiment_id: int, mp4: Path, cfg: LoadConfig) -> subprocess.Popen:
    spec = run_dir / "worker_spec.json"
    spec.write_text(json.dumps({"url": url, "data_dir": str(data_dir), "run_dir": str(run_dir),
                                "experiment_id": experiment_id, "mp4": str(mp4), "config": asdict(cfg)}))
    log = open(run_dir / "worker.log", "ab")
    return subprocess.Popen([sys.executable, __file__, "--inserter", str(spec)], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, env=dict(os.environ, MUJOCO_GL="egl"))


# --------------------------------------------------------------------------- seeding
def _tiny_mp4(path: Path) -> Path:
    """A 2-frame 16×16 MP4, written once; every clip row's file is a hard link to it."""
    import imageio_ffmpeg
    import numpy as np

    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(str(path), (16, 16), fps=30, macro_block_size=1, ffmpeg_log_level="error",
                                         output_params=["-f", "mp4"])
    writer.send(None)
    for v in (0, 128):
        writer.send(np.full((16, 16, 3), v, dtype=np.uint8))
    writer.close()
    return path


def seed(url: str, data_dir: Path, cfg: LoadConfig) -> tuple[int, list[tuple[int, str]], str, Path]:
    """Schema, experiment, labellers, an admin, and round 0 through the worker's path.

    Returns (experiment id, [(labeller id, token)], admin token, the MP4)."""
    from app.auth import create_labeller
    from app.db import Database, upgrade
    from app.models import Experiment
    from app.settings import Settings

    upgrade(url)
    db = Database(Settings(data_dir=data_dir), url=url)
    with db.session() as s:
        exp = Experiment(name="load", env_id="Hopper-v5", description="Hop forward.",
                         config={"labels_per_pair": 1, "max_backlog": cfg.max_backlog, "query_strategy": "uniform"})
        s.add(exp)
        s.flush()
        exp_id = exp.id
        labellers = []
        for i in range(cfg.labellers):
            lab, token = create_labeller(s, f"load-{i}")
            labellers.append((lab.id, token))
        _, admin = create_labeller(s, "load-admin", role="admin")
    db.dispose()
    mp4 = _tiny_mp4(data_dir / "bench" / "tiny.mp4")
    w = _worker_for(url, data_dir, exp_id)
    publish_round(w, 0, cfg.seed_clips, cfg.max_backlog, mp4)
    w.db.dispose()
    return exp_id, labellers, admin, mp4


# --------------------------------------------------------------------------- the labellers
@dataclass
class Handout:
    labeller_id: int
    assignment_id: int
    comparison_id: int
    got: float  # wall clock when the response arrived
    expires: float  # the lease's expires_at (server clock = this machine's clock)
    answer_sent: float | None = None
    answer_back: float | None = None
    status: int | None = None

    @property
    def held_until(self) -> float:
        """The latest moment the lease is certainly still held."""
        return min(self.expires, self.answer_sent if self.answer_sent is not None else float("inf"))


@dataclass
class Record:
    handouts: list[Handout] = field(default_factory=list)
    acked: dict[int, tuple[int, int, str]] = field(default_factory=dict)  # label id -> (comparison, labeller, choice)
    created_in_window: int = 0
    next_s: list[float] = field(default_factory=list)
    submit_s: list[float] = field(default_factory=list)
    statuses: Counter = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)
    empty: int = 0
    abandoned: int = 0
    resent: int = 0  # submits sent again after the server closed a kept-alive connection
    late_accepted: int = 0
    late_gone: int = 0


def _epoch(iso: str) -> float:
    return dt.datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _bad_body(rec: Record, what: str, r: httpx.Response) -> bool:
    if r.status_code >= 500 or "database is locked" in r.text.lower():
        rec.failures.append(f"{what}: {r.status_code} {r.text[:200]}")
        return True
    return False


async def labeller(lab_id: int, token: str, base: str, exp_id: int, cfg: LoadConfig, stop_at: float,
                   record_after: float, rec: Record, rng: random.Random) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=60) as c:
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            try:
                r = await c.get(f"/api/v1/experiments/{exp_id}/next")
            except httpx.HTTPError as exc:
                rec.failures.append(f"next: transport error {exc!r}")
                await asyncio.sleep(0.1)
                continue
            t1 = time.perf_counter()
            rec.statuses[f"next {r.status_code}"] += 1
            if r.status_code != 200 or _bad_body(rec, "next", r):
                if r.status_code != 200 and not _bad_body(rec, "next", r):
                    rec.failures.append(f"next: unexpected {r.status_code} {r.text[:200]}")
                await asyncio.sleep(0.05)
                continue
            a = r.json()["assignment"]
            if t0 >= record_after:
                rec.next_s.append(t1 - t0)
            if a is None:
                rec.empty += 1
                await asyncio.sleep(0.05)
                continue
            h = Handout(lab_id, a["assignment_id"], a["comparison_id"], time.time(), _epoch(a["expires_at"]))
            rec.handouts.append(h)
            if rng.random() < cfg.abandon and stop_at - time.perf_counter() > cfg.lease_seconds + 1.5:
                rec.abandoned += 1  # away from the keyboard: the lease runs out, then a late answer
                await asyncio.sleep(max(0.0, h.expires - time.time()) + 0.3)
            choice = rng.choice(CHOICES)
            t2 = time.perf_counter()
            h.answer_sent = time.time()
            body = {"assignment_id": h.assignment_id, "choice": choice, "response_ms": 900}
            try:
                try:
                    r = await c.post("/api/v1/labels", json=body)
                except (httpx.ReadError, httpx.RemoteProtocolError):
                    # The server closed the kept-alive connection as this request went out
                    # (an idle labeller past uvicorn's keep-alive timeout): nothing reached
                    # it, and the page's outbox sends the label again (a repeat is a 200),
                    # so this client does too, once.
                    rec.resent += 1
                    r = await c.post("/api/v1/labels", json=body)
            except httpx.HTTPError as exc:
                rec.failures.append(f"submit: transport error {exc!r}")
                continue
            t3 = time.perf_counter()
            h.answer_back, h.status = time.time(), r.status_code
            rec.statuses[f"submit {r.status_code}"] += 1
            late = h.answer_back >= h.expires
            if r.status_code in (200, 201):
                body = r.json()
                rec.acked[body["id"]] = (body["comparison_id"], lab_id, body["choice"])
                if late:
                    rec.late_accepted += 1
                if r.status_code == 201 and t2 >= record_after:
                    rec.created_in_window += 1
                    rec.submit_s.append(t3 - t2)
            elif r.status_code == 410 and late:
                rec.late_gone += 1  # the lease ran out and the pair went to someone else: fine
            elif not _bad_body(rec, "submit", r):
                rec.failures.append(f"submit: unexpected {r.status_code} (late={late}) {r.text[:200]}")


async def run_labellers(base: str, labellers: list[tuple[int, str]], exp_id: int, cfg: LoadConfig) -> tuple[Record, float]:
    rec = Record()
    start = time.perf_counter()
    record_after = start + cfg.warmup
    stop_at = record_after + cfg.duration
    await asyncio.gather(*(
        labeller(lab_id, token, base, exp_id, cfg, stop_at, record_after, rec, random.Random(lab_id))
        for lab_id, token in labellers
    ))
    return rec, min(time.perf_counter(), stop_at) - record_after


# --------------------------------------------------------------------------- the checks
def overlapping_holders(handouts: list[Handout], wanted: dict[int, int]) -> list[str]:
    """Pairs held by more distinct labellers at once than they want labels (check 2)."""
    problems = []
    by_pair: dict[int, list[Handout]] = defaultdict(list)
    for h in handouts:
        by_pair[h.comparison_id].append(h)
    for comp, hs in by_pair.items():
        events = sorted([(h.got, 1, h.labeller_id) for h in hs] + [(h.held_until, -1, h.labeller_id) for h in hs],
                        key=lambda e: (e[0], e[1]))  # ends before starts at the same instant
        holding: Counter = Counter()
        for t, delta, who in events:
            holding[who] += delta
            if delta > 0 and sum(1 for n in holding.values() if n > 0) > wanted.get(comp, 1):
                holders = sorted(w for w, n in holding.items() if n > 0)
                problems.append(f"pair {comp} held by labellers {holders} at once (wants {wanted.get(comp, 1)})")
                break
    return problems


def check(url: str, base: str, admin: str, exp_id: int, rec: Record) -> tuple[dict[str, Any], list[str]]:
    """Checks 1 and 2 against the export and the database; returns (facts, failures)."""
    from sqlalchemy import func, select

    from app.db import Database
    from app.models import Comparison, Label
    from app.settings import Settings

    failures: list[str] = []
    r = httpx.get(f"{base}/api/v1/labels/export", params={"format": "jsonl", "experiment_id": exp_id},
                  headers={"Authorization": f"Bearer {admin}"}, timeout=120)
    if r.status_code != 200:
        return {}, [f"export: {r.status_code} {r.text[:200]}"]
    rows = [json.loads(line) for line in r.text.splitlines() if line.strip()]
    times = Counter(row["label_id"] for row in rows)
    by_id = {row["label_id"]: row for row in rows}
    doubled = [i for i, n in times.items() if n > 1]
    if doubled:
        failures.append(f"{len(doubled)} label ids appear more than once in the export, e.g. {doubled[:5]}")
    missing = [i for i in rec.acked if i not in by_id]
    if missing:
        failures.append(f"{len(missing)} acknowledged labels are missing from the export, e.g. {missing[:5]}")
    wrong = [i for i, (comp, who, choice) in rec.acked.items() if i in by_id and
             (by_id[i]["comparison_id"], by_id[i]["labeller_id"], by_id[i]["choice"]) != (comp, who, choice)]
    if wrong:
        failures.append(f"{len(wrong)} exported labels differ from what was acknowledged, e.g. {wrong[:5]}")
    db = Database(Settings(), url=url)
    with db.read_session() as s:
        wanted = dict(s.execute(select(Comparison.id, Comparison.labels_wanted).where(Comparison.experiment_id == exp_id)).all())
        done = dict(s.execute(select(Comparison.id, Comparison.labels_done).where(Comparison.experiment_id == exp_id)).all())
        n_pairs = s.scalar(select(func.count()).select_from(Comparison).where(Comparison.experiment_id == exp_id))
        n_labels = s.scalar(select(func.count()).select_from(Label).where(Label.experiment_id == exp_id))
    db.dispose()
    answers = Counter(row["comparison_id"] for row in rows if row["choice"] != "skip")
    over = [c for c, n in answers.items() if n > wanted.get(c, 1)]
    if over:
        failures.append(f"{len(over)} pairs have more answers than they want, e.g. {over[:5]}")
    off = [c for c in set(answers) | set(done) if done.get(c, 0) != answers.get(c, 0)]
    if off:
        failures.append(f"{len(off)} pairs' labels_done differ from their answers, e.g. {off[:5]}")
    if n_labels != len(rows):
        failures.append(f"the export has {len(rows)} rows, the database {n_labels} labels")
    failures += overlapping_holders(rec.handouts, wanted)[:20]
    facts = {"exported_labels": len(rows), "pairs_in_db": n_pairs}
    return facts, failures


# --------------------------------------------------------------------------- one run

def _run_async(coro: Any) -> Any:
    """``asyncio.run`` here, or in a helper thread when this thread already runs an event
    loop (a caller inside async code, or a test after Playwright's sync API)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(asyncio.run, coro).result()

def run(url: str, work: Path, cfg: LoadConfig) -> dict[str, Any]:
    """One load run on the database at ``url`` (migrated here); ``work`` holds the data dir and logs."""
    data_dir = work / "data"
    t = time.perf_counter()
    exp_id, labellers, admin, mp4 = seed(url, data_dir, cfg)
    seed_s = time.perf_counter() - t
    inserter = _start_inserter(url, data_dir, work, exp_id, mp4, cfg)
    proc = None
    try:
        proc, base = start_server(url, data_dir, work / "uvicorn.log", cfg.workers,
                                  PREFLAB_LEASE_SECONDS=str(cfg.lease_seconds))
        deadline = time.monotonic() + 60
        while not (work / "worker.ready").exists():
            if inserter.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the worker did not start: {(work / 'worker.log').read_text()[-2000:]}")
            time.sleep(0.1)
        calib, load_at_start = calibrate(), os.getloadavg()[0]
        server_cpu0, client_cpu0 = cpu_seconds(proc.pid), client_cpu()
        rec, window = _run_async(run_labellers(base, labellers, exp_id, cfg))
        server_cpu, loadgen_cpu = cpu_seconds(proc.pid) - server_cpu0, client_cpu() - client_cpu0
        (work / "worker.stop").write_text("stop\n")
        inserter.wait(60)
        worker = json.loads((work / "worker.json").read_text())
        facts, failures = check(url, base, admin, exp_id, rec)
        # The worker's newest clips are served (a labeller's next pair, its left clip).
        auth = {"Authorization": f"Bearer {labellers[0][1]}"}
        r = httpx.get(f"{base}/api/v1/experiments/{exp_id}/next", headers=auth)
        a = r.json().get("assignment") if r.status_code == 200 else None
        if a is not None and (media := httpx.get(base + a["left"]["url"], headers=auth)).status_code != 200:
            failures.append(f"clip {a['left']['url']}: {media.status_code}")
    finally:
        if proc is not None:
            stop(proc)
        if inserter.poll() is None:
            (work / "worker.stop").write_text("stop\n")
            try:
                inserter.wait(30)
            except subprocess.TimeoutExpired:
                inserter.kill()
    failures = rec.failures + [f"worker: {e}" for e in worker["errors"]] + failures
    server_log = (work / "uvicorn.log").read_text(errors="replace")
    if "Traceback" in server_log or "database is locked" in server_log:
        failures.append(f"the server logged an error: {server_log[-1500:]}")
    result = {
        "date": dt.date.today().isoformat(),
        "machine": machine(),
        "db": "sqlite" if url.startswith("sqlite") else "postgres",
        **asdict(cfg),
        "seed_s": round(seed_s, 1),
        "measured_s": round(window, 2),
        "labels_per_s": round(rec.created_in_window / window, 1),
        "next_p50_ms": round(pct(rec.next_s, 0.50), 1),
        "next_p99_ms": round(pct(rec.next_s, 0.99), 1),
        "submit_p50_ms": round(pct(rec.submit_s, 0.50), 1),
        "submit_p99_ms": round(pct(rec.submit_s, 0.99), 1),
        "acknowledged_labels": len(rec.acked),
        "handouts": len(rec.handouts),
        "empty_queue_answers": rec.empty,
        "abandoned": rec.abandoned,
        "resent_after_closed_connection": rec.resent,
        "late_answers_accepted": rec.late_accepted,
        "late_answers_410": rec.late_gone,
        "statuses": dict(sorted(rec.statuses.items())),
        "worker_rounds": worker["rounds"],
        "worker_clips": worker["clips"],
        "worker_pairs_inserted": worker["pairs"],
        "worker_round_p50_ms": round(pct(worker["round_s"], 0.5), 1),
        "worker_round_max_ms": round(1000 * max(worker["round_s"], default=float("nan")), 1),
        "worker_topup_p50_ms": round(pct(worker["topup_s"], 0.5), 1),
        "worker_topup_p99_ms": round(pct(worker["topup_s"], 0.99), 1),
        **facts,
        "server_cpu_ms_per_label": round(1000 * server_cpu / max(1, len(rec.acked)), 2),
        "loadgen_cpu_ms_per_label": round(1000 * loadgen_cpu / max(1, len(rec.acked)), 2),
        "python_1M_loop_ms": round(calib, 1),
        "load_average_1m_at_start": round(load_at_start, 2),
        "load_average_1m_at_end": round(os.getloadavg()[0], 2),
        "failures": failures[:30],
        "n_failures": len(failures),
        "ok": not failures,
    }
    return result


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--inserter":
        inserter_main(Path(sys.argv[2]))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--db", choices=("sqlite", "postgres"), default="sqlite")
    d = LoadConfig()
    for name, value in asdict(d).items():
        p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    p.add_argument("--json", type=Path, help="Also write the results here.")
    args = p.parse_args()
    cfg = LoadConfig(**{k: getattr(args, k) for k in asdict(d)})
    work = Path(tempfile.mkdtemp(prefix="preflab-load-"))
    print(f"{args.db}, {cfg.labellers} labellers, {cfg.workers} uvicorn worker(s), {cfg.duration:g} s; files in {work}")
    if args.db == "postgres":
        with fresh_postgres() as url:
            result = run(url, work, cfg)
    else:
        result = run(f"sqlite:///{work / 'preflab.db'}", work, cfg)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    sys.exit(0 if result["ok"] else 1)


if __name__ == "__main__":
    main()
