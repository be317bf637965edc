"""How fast does a label reach the reward model, and where does the worker's time go?

Runs the real server and the real worker (separate processes) on a fresh SQLite database
with the product's default settings (``--set`` changes any) and the bundled Hopper demos, while an oracle
teacher labels over HTTP as fast as pairs appear. After ``--rounds`` PPO rounds it prints,
per round, the seconds from each label landing to the first reward fit that used it (a
live fit while the round waited, or the round's own; mean, p90 and max over the round's
labels), and the share of worker wall time per stage.

    .venv/bin/python benchmarks/bench_worker.py --rounds 2 [--set steps=100000 --set labels=100]

``--rounds`` is the experiment's ``rounds`` setting: the run's label and step budgets
(``labels``, ``steps``) are split over that many rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], help="experiment setting key=value")
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    parser.add_argument(
        "--think-seconds", type=float, default=2.0, help="the teacher's pause per answer (2 s: a fast person)"
    )
    args = parser.parse_args()

    import subprocess

    from sqlalchemy import select

    from app.auth import create_labeller
    from app.db import Database, upgrade
    from app.models import Experiment, Metric
    from app.settings import Settings
    from benchmarks._loadgen import start_server
    from preflab.serverproc import stop as stop_process
    from preflab.commands._common import parse_key_values
    from trainer.teacher_client import TeacherClient

    from app.contract.settings import experiment_problem

    overrides = parse_key_values(args.set, "--set", example="--set segment_seconds=1.5")
    config = {**overrides, "rounds": args.rounds}
    problem = experiment_problem("Hopper-v5", config)
    if problem:  # before a server starts: the worker would refuse the experiment anyway
        raise SystemExit(problem)
    tmp = Path(tempfile.mkdtemp(prefix="preflab-bench-worker-"))
    url = f"sqlite:///{tmp / 'preflab.db'}"
    data = tmp / "data"
    upgrade(url)
    server_proc, server_url = start_server(url, data, tmp / "uvicorn.log")
    db = Database(Settings(), url=url)
    with db.session() as s:
        exp = Experiment(name="hopper", env_id="Hopper-v5", description="hop", config=config)
        s.add(exp)
        s.flush()
        exp_id = exp.id
        _, admin = create_labeller(s, "admin", role="admin")
        _, teacher = create_labeller(s, "oracle")
    started = time.perf_counter()
    worker = subprocess.Popen(
        [sys.executable, "-m", "preflab", "worker", "--experiment", "hopper"],
        env=dict(os.environ, PREFLAB_DATABASE_URL=url, PREFLAB_DATA_DIR=str(data)),
        stdout=open(tmp / "worker.log", "wb"),
        stderr=subprocess.STDOUT,
    )
    client = TeacherClient(
        server_url, exp_id, labeller_token=teacher, admin_token=admin, data_dir=data, think_seconds=args.think_seconds
    )
    stop = threading.Event()
    thread = threading.Thread(target=client.run, args=(stop,), kwargs={"poll_seconds": 0.2}, daemon=True)
    thread.start()
    try:
        worker.wait()
    finally:
        stop.set()
        thread.join(10)
        stop_process(server_proc)
    wall = time.perf_counter() - started
    if worker.returncode != 0:
        print((tmp / "worker.log").read_text()[-3000:])
        raise SystemExit(f"worker failed ({worker.returncode}); logs in {tmp}")
    with db.read_session() as s:
        rows = s.execute(select(Metric.round_index, Metric.name, Metric.value).where(Metric.experiment_id == exp_id)).all()
    db.dispose()
    per_round: dict[int, dict[str, float]] = {}
    for r, name, value in rows:
        per_round.setdefault(r if r is not None else -1, {})[name] = value
    stages = ["bc", "rollout", "render", "database", "query_selection", "reward_preview", "fit", "ppo", "evaluate"]
    totals = {k: sum(m.get(f"seconds_{k}", 0.0) for m in per_round.values()) for k in stages}
    busy = sum(totals.values())
    waits = sum(m.get("seconds_wait", 0.0) for m in per_round.values())
    print(
        f"worker wall time {wall:.0f} s for {args.rounds} rounds; {len(client.submitted)} labels "
        f"(teacher pause {args.think_seconds} s per answer)"
    )
    print("round  label→model mean/p90/max s   live fits s   wait_s   ppo_s  render_s  labels")
    labelled = [r for r in sorted(k for k in per_round if k >= 0) if "label_to_model_mean_s" in per_round[r]]
    for r in sorted(k for k in per_round if k >= 0):
        m = per_round[r]
        print(
            f"{r:>5}  {m.get('label_to_model_mean_s', float('nan')):>8.1f} / {m.get('label_to_model_p90_s', float('nan')):>5.1f} / "
            f"{m.get('label_to_model_max_s', float('nan')):>5.1f}   {m.get('seconds_reward_preview', float('nan')):>11.1f}  "
            f"{m.get('seconds_wait', float('nan')):>6.1f}  {m.get('seconds_ppo', float('nan')):>6.1f}  "
            f"{m.get('seconds_render', float('nan')):>8.1f}  {m.get('labels_total', float('nan')):>6.0f}"
        )
    if labelled:
        # Rounds ask for about as many labels each, so the mean of the rounds' means is the run's.
        mean = sum(per_round[r]["label_to_model_mean_s"] for r in labelled) / len(labelled)
        worst_p90 = max(per_round[r]["label_to_model_p90_s"] for r in labelled)
        print(f"label → model over the run: mean {mean:.1f} s; p90 at most {worst_p90:.1f} s (the worst round's)")
    print("share of busy worker time (excluding waiting for labels, %.0f s):" % waits)
    for k in stages:
        print(f"  {k:<16} {totals[k]:8.1f} s  {100 * totals[k] / busy:5.1f} %")
    if args.out:
        args.out.write_text(json.dumps({"wall_s": wall, "per_round": per_round, "totals": totals, "wait_s": waits}, indent=2))


if __name__ == "__main__":
    main()
