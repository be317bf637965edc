"""A benchmark cell on the product path: the real labelling server (uvicorn, a SQLite file),
the trainer worker, and a B-Pref teacher labelling through the REST API at a chosen pace
(or a crowd of them with an operator marking gold pairs: ``trainer.bench.crowd``), all on
the cell's directory. The worker's run directory is the cell directory itself, so
the grid reads it as it reads an in-process run (``metrics.csv``, ``state.json``,
``selection.json``) and a stopped cell resumes where its worker stopped.

``python -m trainer.bench run-product-cell DIR`` runs one (the grid starts it).
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from app.contract.settings import RUN_ONLY, LearningSettings
from trainer.bench.crowd import CROWDS, Crowd, GoldOperator, member_names, write_report

EXPERIMENT = "cell"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _setup(directory: Path, config: LearningSettings, crowd: Crowd | None = None) -> tuple[str, int, dict[str, Any]]:
    """Database, experiment and tokens in ``directory`` (kept across restarts)."""
    from sqlalchemy import select

    from app.auth import create_labeller
    from app.db import Database, upgrade
    from app.models import Experiment
    from app.settings import Settings

    url = f"sqlite:///{directory / 'preflab.db'}"
    upgrade(url)
    db = Database(Settings(data_dir=directory), url=url)
    tokens_path = directory / "tokens.json"
    try:
        with db.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == EXPERIMENT))
            if exp is None:
                settings = {k: v for k, v in config.dump().items() if k not in RUN_ONLY}
                exp = Experiment(name=EXPERIMENT, env_id=config.env_id, description="benchmark cell", config=settings)
                s.add(exp)
                s.flush()
                _, admin = create_labeller(s, "bench-admin", role="admin")
                _, teacher = create_labeller(s, f"teacher-{config.teacher}")
                members = [create_labeller(s, name)[1] for name in member_names(crowd)] if crowd else []
                tokens_path.write_text(json.dumps({"admin": admin, "teacher": teacher, "crowd": members}))
            exp_id = exp.id
    finally:
        db.dispose()
    return url, exp_id, json.loads(tokens_path.read_text())


def _start_server(directory: Path, url: str, port: int) -> subprocess.Popen[bytes]:
    secret_path = directory / "secret"
    if not secret_path.exists():
        secret_path.write_text(secrets.token_urlsafe(32))
    env = dict(
        os.environ,
        PREFLAB_DATA_DIR=str(directory),
        PREFLAB_DATABASE_URL=url,
        PREFLAB_SECRET=secret_path.read_text(),
        PREFLAB_HOST="127.0.0.1",
        PREFLAB_PORT=str(port),
    )
    cmd = [sys.executable, "-m", "preflab", "serve", "--host", "127.0.0.1", "--port", str(port), "--no-upgrade",
           "--log-level", "warning"]  # fmt: skip
    with open(directory / "server.log", "ab") as log:  # the child keeps its own copy of the handle
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"the server did not start; see {directory / 'server.log'}")


def run_product_cell(directory: Path, settings: dict[str, Any]) -> int:
    """Run (or resume) one product-path cell; returns 0 once its worker finished."""
    import logging

    from app.db import Database
    from app.settings import Settings
    from trainer.teacher_client import TeacherClient
    from trainer.teachers import make_teacher
    from trainer.worker import ExperimentWorker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # the teacher's every poll
    directory = directory.resolve()
    config = LearningSettings(**settings["config"])
    crowd = CROWDS[settings["crowd"]] if settings.get("crowd") else None
    if crowd is not None:  # the crowd's overlap: agreement is measured on shared pairs
        config = config.changed(labels_per_pair=crowd.labels_per_pair, auto_gold_share=crowd.auto_gold_share)
    url, exp_id, tokens = _setup(directory, config, crowd)
    port = _free_port()
    server = _start_server(directory, url, port)
    base = f"http://127.0.0.1:{port}"
    pace = float(settings.get("pace", 0.0))

    def labeller(token: str, teacher: Any, seed: int) -> TeacherClient:
        return TeacherClient(base, exp_id, labeller_token=token, admin_token=tokens["admin"], teacher=teacher,
                             data_dir=directory, seed=seed, think_seconds=pace)  # fmt: skip

    if crowd is None:
        clients = [labeller(tokens["teacher"], make_teacher(config.teacher, **config.teacher_params), config.seed)]
    else:  # each member its own labeller, teacher and stream of random numbers
        clients = [
            labeller(token, make_teacher(kind), config.seed * 1000 + i)
            for i, (kind, token) in enumerate(zip(crowd.labellers, tokens["crowd"], strict=True))
        ]
    stop = threading.Event()
    threads = [threading.Thread(target=c.run, args=(stop,), kwargs={"poll_seconds": 0.5}, daemon=True) for c in clients]
    operator = reader = None
    if crowd is not None:
        reader = labeller(tokens["admin"], "oracle", 0)  # its own client: reads clips' true rewards, labels nothing
        clients.append(reader)
        if crowd.gold_share > 0:
            operator = GoldOperator(base, exp_id, tokens["admin"], reader.rewards, crowd.gold_share, config.seed)
            threads.append(threading.Thread(target=operator.run, args=(stop,), daemon=True))
    for t in threads:
        t.start()
    db = Database(Settings(data_dir=directory), url=url)
    try:
        worker = ExperimentWorker(db, exp_id, data_dir=directory, root=directory)
        worker.run()
        if crowd is not None and worker.finished_run:
            write_report(directory, base, exp_id, tokens["admin"], crowd, rewards=reader.rewards if reader else None)
        return 0 if worker.finished_run else 1
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        for c in clients:
            c.close()
        if operator is not None:
            operator.close()
        server.terminate()
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
        db.dispose()
