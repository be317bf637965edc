"""``preflab up``: the embedded default. One command on a fresh machine: SQLite in the data
dir, a Hopper-v5 experiment from the bundled demos, an operator and a labeller token, the
labelling server and the trainer worker (and optionally a synthetic teacher).

It runs in three steps and, when one fails, says which:

1. **checks**, which change nothing: no other ``preflab up`` on this data dir
   (``up.lock``, locked while it runs, says where that one serves), the port free, the
   teacher known, the experiment's name, env id, description and settings as the REST
   API would take them, and for an experiment that exists, no live worker holding its
   lease and settings the worker accepts;
2. **preparation**: the data dir, the secret, the schema, the experiment, the tokens;
3. **start**: the server (until ``/healthz`` answers), the worker (until it holds the
   experiment's lease), the teacher (until it has signed in). Only then are the banner
   and the links printed. A part that fails, then or later, stops the others and ``up``
   exits 1 naming it.
"""

from __future__ import annotations

import datetime as dt
import errno
import fcntl
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import typer

from preflab.commands._common import api_fields, database, default_demos, fail, sqlite_path

TASKS = {
    "Hopper": "Hop forward as fast as possible without falling over.",
    "Humanoid": "Walk forward as fast as possible without falling over.",
}
"""What a new experiment's labellers are told, by env name, unless --description says."""


def default_experiment(env: str) -> tuple[str, str]:
    """The name and task description ``preflab up`` gives a new experiment of ``env``:
    ``hopper`` for Hopper-v5, ``humanoid`` for Humanoid-v5."""
    name = env.split("-")[0]
    return name.lower(), TASKS.get(name, "Do what the demonstrations do, as well as possible.")


LOCK_FILE = "up.lock"
SERVER_START_S = 60.0
WORKER_START_S = 300.0  # it imports torch and MuJoCo, then takes the lease
TEACHER_START_S = 120.0


def register(app: typer.Typer) -> None:
    app.command("up")(up)


def _secret(data_dir: Path) -> str:
    """The configured secret, or one generated once and kept in the data dir."""
    from app.settings import PLACEHOLDER_SECRET, get_settings

    configured = get_settings().secret
    if configured != PLACEHOLDER_SECRET:
        return configured
    path = data_dir / "secret"
    if not path.exists():
        path.write_text(secrets.token_urlsafe(32))
        path.chmod(0o600)
    return path.read_text().strip()


def _tokens(db: Any, data_dir: Path, names: list[tuple[str, str]]) -> dict[str, str]:
    """Tokens of the local operator/labellers, kept in data_dir/tokens.json (mode 600)."""
    from sqlalchemy import select

    from app.auth import create_labeller, rotate_token, token_expired
    from app.models import Labeller

    path = data_dir / "tokens.json"
    tokens: dict[str, str] = json.loads(path.read_text()) if path.exists() else {}
    with db.session() as s:
        for name, role in names:
            row = s.scalar(select(Labeller).where(Labeller.name == name))
            if row is None:
                _, tokens[name] = create_labeller(s, name, role=role)
            elif name not in tokens or token_expired(row):
                tokens[name] = rotate_token(s, row)  # the token file was lost, or the token expired
    path.write_text(json.dumps(tokens, indent=2))
    path.chmod(0o600)
    return tokens


def up(
    experiment: str = typer.Option(
        None, help="Experiment to create (if missing) and train (default: the env's name, e.g. hopper)."
    ),
    env: str = typer.Option("Hopper-v5", help="Env of a newly created experiment (needs bundled demos or --demos)."),
    demos: Path = typer.Option(None, help="Demo file for a new experiment (default: the bundled demos of --env)."),
    description: str = typer.Option(
        None, help="Task description for a new experiment (default: the env's task, e.g. hop forward)."
    ),
    teacher: str = typer.Option(None, help="Let a synthetic teacher label (oracle, stoc, mistake, ...)."),
    host: str = typer.Option(None, help="Listen address (default PREFLAB_HOST)."),
    port: int = typer.Option(None, min=1, max=65535, help="Port (default PREFLAB_PORT)."),
    worker: bool = typer.Option(True, help="Start the trainer worker."),
    set_: list[str] = typer.Option([], "--set", help="Trainer setting key=value for a new experiment."),
) -> None:
    """Run everything locally: database, experiment, tokens, server, worker (and teacher).

    Everything is checked before anything starts; the links are printed once the server,
    the worker and the teacher all run. Exits 1 naming the part that failed."""
    from app.settings import get_settings

    named, task = default_experiment(env)
    experiment = experiment or named
    description = description if description is not None else task
    settings = get_settings()
    data_dir = settings.data_dir.resolve()
    host = host or settings.host
    port = port or settings.port
    base = f"http://{_link_host(host)}:{port}"
    db_url = settings.resolved_database_url

    # 1. Checks: nothing is written before all of them pass.
    if where := _running_elsewhere(data_dir):
        fail(where)
    if problem := _port_problem(host, port):
        fail(problem)
    names = [("operator", "admin"), ("labeller", "labeller")]
    if teacher is not None:
        from app.api.schemas import LabellerCreate
        from trainer.teachers import PRESETS

        if teacher not in PRESETS:
            fail(f"--teacher: unknown teacher {teacher!r}; choose one of {', '.join(PRESETS)}.", code=2)
        api_fields(LabellerCreate, {"name": "--teacher"}, name=f"teacher-{teacher}", role="labeller")
        names.append((f"teacher-{teacher}", "labeller"))
    from preflab.commands.experiment import parse_config

    config = parse_config(None, set_)
    existing = _existing_experiment(db_url, experiment)
    if existing is None:
        config = _new_experiment_config(experiment, env, description, config, demos)
    else:
        _check_existing(existing, worker, bool(set_ or demos))

    # 2. Preparation.
    data_dir.mkdir(parents=True, exist_ok=True)
    lock = _claim(data_dir, {"pid": os.getpid(), "url": base, "host": host, "port": port,
                             "started_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds")})  # fmt: skip
    secret = _secret(data_dir)
    from app.db import upgrade

    try:
        upgrade(db_url)
    except Exception as exc:  # noqa: BLE001 - any failure is shown to the operator with what to do
        fail(f"Could not prepare the database: {exc}\nCheck PREFLAB_DATABASE_URL.")
    exp_id = _ensure_experiment(experiment, env, description, config)
    with database() as db:
        tokens = _tokens(db, data_dir, names)

    # 3. Start.
    env_vars = dict(os.environ)
    env_vars.update(
        PREFLAB_DATA_DIR=str(data_dir),
        PREFLAB_DATABASE_URL=db_url,
        PREFLAB_SECRET=secret,
        PREFLAB_HOST=host,
        PREFLAB_PORT=str(port),
        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
    )
    py = [sys.executable, "-m", "preflab"]
    procs: dict[str, subprocess.Popen] = {}
    stop = {"now": False}
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    failed: str | None = None
    try:
        typer.echo(f"Starting the server on {base} ...")
        procs["server"] = subprocess.Popen(
            py + ["serve", "--host", host, "--port", str(port), "--no-upgrade", "--log-level", "warning"], env=env_vars
        )
        _wait_server(base, procs["server"], port)
        trainer_line = (
            "  Trainer:        not started (--no-worker): start one with preflab worker --experiment " + experiment
        )
        if worker:
            typer.echo("Starting the trainer worker (it loads torch and MuJoCo first) ...")
            procs["worker"] = subprocess.Popen(py + ["worker", "--experiment", experiment], env=env_vars)
            if _wait_worker(procs["worker"], exp_id, stop):
                trainer_line = f"  Trainer:        running (pid {procs['worker'].pid})"
            else:
                procs.pop("worker")
                trainer_line = (
                    "  Trainer:        finished: nothing left to train (preflab status says which policy it ships)"
                )
        if teacher:
            typer.echo(f"Starting the {teacher} teacher ...")
            with tempfile.TemporaryDirectory(prefix="preflab-up-") as tmp:
                ready = Path(tmp) / "teacher-ready"
                teach_env = dict(
                    env_vars, PREFLAB_TEACHER_TOKEN=tokens[f"teacher-{teacher}"], PREFLAB_ADMIN_TOKEN=tokens["operator"]
                )
                procs["teacher"] = subprocess.Popen(
                    py
                    + [
                        "teach",
                        "--experiment",
                        experiment,
                        "--teacher",
                        teacher,
                        "--url",
                        base,
                        "--ready-file",
                        str(ready),
                    ],
                    env=teach_env,
                )
                _wait_teacher(procs["teacher"], ready, stop)
        if stop["now"]:
            return
        typer.echo("")
        typer.secho("preflab is up.", bold=True)
        typer.echo(f"  Label clips:    {base}/t/{tokens['labeller']}")
        typer.echo(f"  Dashboard:      {base}/t/{tokens['operator']}?next=/experiments/{exp_id}/dashboard")
        typer.echo(f"  API docs:       {base}/docs   (admin token in {data_dir / 'tokens.json'})")
        typer.echo(f"  Status:         preflab status --experiment {experiment}")
        typer.echo(trainer_line)
        if teacher:
            typer.echo(f"  Teacher:        {teacher}, labelling (pid {procs['teacher'].pid})")
        typer.echo("  The first clips appear once behavioural cloning and the first rollouts finish. Ctrl-C stops.")
        failed = _supervise(procs, stop)
    except _PartFailed as exc:
        failed = str(exc)
    except KeyboardInterrupt:
        pass
    finally:
        _stop(procs)
        os.close(lock)
        signal.signal(signal.SIGTERM, previous)  # a caller in the same process gets its own back
    if failed:
        fail(failed)


class _PartFailed(Exception):
    """A part (server, worker, teacher) did not start or stopped: the message names it."""


def _link_host(host: str) -> str:
    """The host to print in links: a wildcard address is reached on 127.0.0.1."""
    if host in ("0.0.0.0", "::", ""):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def _lock_owner(path: Path) -> str:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        info = {}
    pid = info.get("pid", "?")
    return (
        f"preflab up is already running on the data dir {path.parent}: pid {pid}, serving "
        f"{info.get('url', '(address unknown)')} since {info.get('started_at', '?')}. Stop it first "
        f"(Ctrl-C where it runs, or `kill {pid}`), or give this one another PREFLAB_DATA_DIR. Nothing was changed."
    )


def _running_elsewhere(data_dir: Path) -> str | None:
    """Where another ``preflab up`` on ``data_dir`` runs (None: none does). Only looks:
    creates nothing."""
    path = data_dir / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return _lock_owner(path)
    finally:
        os.close(fd)  # closing drops a lock taken here
    return None


def _claim(data_dir: Path, info: dict[str, Any]) -> int:
    """Lock ``data_dir/up.lock`` for as long as this process lives (the kernel drops the
    lock when it ends, however it ends) and write where this ``up`` serves into it.
    Returns the descriptor, which children do not inherit."""
    path = data_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        fail(_lock_owner(path))
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps(info).encode())
    return fd


def _port_problem(host: str, port: int) -> str | None:
    """Why the server could not listen on host:port (None: it can), found by binding a
    socket the way uvicorn does (SO_REUSEADDR) and closing it again."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        return f"--host {host!r} is not an address to listen on ({exc.strerror}); pass --host 127.0.0.1 or set PREFLAB_HOST."
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (
                    f"Port {port} on {host} is taken: something else listens there (another preflab? "
                    f"`ss -ltnp 'sport = :{port}'` says what). Pass --port N or set PREFLAB_PORT. Nothing was started."
                )
            if exc.errno == errno.EACCES:
                return f"Port {port} needs privileges to listen on; pass --port 1024 or above."
            if exc.errno == errno.EADDRNOTAVAIL:
                return f"--host {host!r} is not an address of this machine; pass --host 127.0.0.1 or set PREFLAB_HOST."
            return f"Cannot listen on {host}:{port} ({exc.strerror}); pass another --host/--port."
    return None


def _existing_experiment(db_url: str, name: str) -> dict[str, Any] | None:
    """The experiment ``name`` if the database already holds it (read only: a database
    that is missing, unmigrated or unreachable holds none; preparation then says why)."""
    from sqlalchemy import select
    from sqlalchemy.exc import SQLAlchemyError

    from app.db import Database
    from app.models import Experiment, WorkerState

    path = sqlite_path(db_url)
    if db_url.startswith("sqlite") and (path is None or not path.is_file()):
        return None
    try:
        db = Database(url=db_url)
    except SQLAlchemyError:
        return None
    try:
        with db.read_session() as s:
            row = s.execute(
                select(Experiment.id, Experiment.env_id, Experiment.config, Experiment.status).where(
                    Experiment.name == name
                )
            ).first()
            if row is None:
                return None
            lease = s.execute(
                select(WorkerState.worker_id, WorkerState.lease_until, WorkerState.heartbeat_at).where(
                    WorkerState.experiment_id == row.id
                )
            ).first()
    except SQLAlchemyError:
        return None
    finally:
        db.dispose()
    return {"name": name, "id": row.id, "env_id": row.env_id, "config": dict(row.config or {}), "status": row.status,
            "lease": None if lease is None else dict(lease._mapping)}  # fmt: skip


def _new_experiment_config(
    name: str, env: str, description: str, config: dict[str, Any], demos: Path | None
) -> dict[str, Any]:
    """The config of the experiment to create, after the checks the API makes and the
    demos' (checked now: BC would otherwise fail minutes later)."""
    from preflab.commands.experiment import check_new_experiment

    options = {"name": "--experiment", "env_id": "--env", "config": "--set"}
    check_new_experiment(name, env, description, config, options)
    if demos is not None:
        if not demos.is_file():
            fail(f"--demos {demos} does not exist; make one with `preflab demos collect`.")
        from trainer.types import DemoFormatError, Demos, check_env_dims

        try:
            loaded = Demos.load(demos)
            check_env_dims(loaded.obs, loaded.actions, env, str(demos))
        except DemoFormatError as exc:
            fail(f"--demos: {exc}")
        config = {**config, "demos": str(demos.resolve())}
    else:
        try:
            default_demos(env)  # collected here, with a progress bar, where the env's demos are made at first use
        except Exception as exc:  # noqa: BLE001 - any failure is shown to the operator with what to do
            fail(f"{exc}\nPass --demos FILE (see `preflab demos collect`).")
    return config


def _check_existing(existing: dict[str, Any], worker: bool, new_only_options: bool) -> None:
    """An experiment that exists is trained as it is: refuse what its worker would
    refuse, and a live worker already holding its lease."""
    from app.contract.settings import experiment_problem

    name = existing["name"]
    if new_only_options:
        typer.echo(
            f"Experiment {name!r} exists: --set and --demos apply to a new experiment only and are not used.", err=True
        )
    if not worker:
        return
    if problem := experiment_problem(existing["env_id"], existing["config"]):
        fail(
            f"The worker would refuse experiment {name!r}: {problem}. Change its config (PATCH /api/v1/experiments/{existing['id']})."
        )
    demos = existing["config"].get("demos")
    if isinstance(demos, str) and demos and not Path(demos).is_file():
        fail(
            f"Experiment {name!r} trains from the demo file {demos}, which does not exist; put it back, or pass --no-worker."
        )
    lease = existing["lease"]
    now = dt.datetime.now(dt.UTC)
    until = lease and lease["lease_until"]
    if until is not None and until.tzinfo is None:
        until = until.replace(tzinfo=dt.UTC)
    if lease and lease["worker_id"] and until and until > now:
        from app.contract.lease import SILENT_HOLDER_S

        beat = lease["heartbeat_at"]
        silent = (now - beat.replace(tzinfo=beat.tzinfo or dt.UTC)).total_seconds() if beat else None
        left = (until - now).total_seconds()
        if silent is None or silent >= SILENT_HOLDER_S:
            typer.echo(
                f"Experiment {name!r} is still leased to worker {lease['worker_id']}, "
                f"{'which never beat' if silent is None else f'silent for {silent:.0f} s'} (stopped?): the worker "
                f"starts once its lease ends, in {left:.0f} s, and resumes after the last complete round.",
                err=True,
            )
            return
        fail(
            f"A trainer worker is already running for experiment {name!r}: {lease['worker_id']} "
            f"(heartbeat {silent:.0f} s ago; its lease runs {left:.0f} s more). Stop it first, "
            f"or pass --no-worker to serve without starting another. Nothing was started."
        )


def _ensure_experiment(name: str, env: str, description: str, config: dict[str, Any]) -> int:
    from sqlalchemy import select

    from app.models import Experiment

    with database() as db, db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == name))
        if exp is None:
            exp = Experiment(name=name, env_id=env, description=description, config=config)
            s.add(exp)
            s.flush()
            typer.echo(f"Created experiment {name!r} ({env}).")
        return exp.id


def _wait_server(base: str, proc: subprocess.Popen, port: int, timeout: float = SERVER_START_S) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        code = proc.poll()
        if code is not None:
            raise _PartFailed(
                f"The server exited with code {code} before answering on {base} (its messages are above); is port {port} taken? Try --port."
            )
        try:
            if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise _PartFailed(f"The server did not answer on {base}/healthz within {timeout:.0f} s; stopped it.")


def _wait_worker(proc: subprocess.Popen, exp_id: int, stop: dict[str, bool], timeout: float = WORKER_START_S) -> bool:
    """Until the worker holds the experiment's lease (True); False if it exited 0 first
    (nothing left to train). Raises _PartFailed if it exited otherwise or took too long."""
    from sqlalchemy import select

    from app.db import Database
    from app.models import WorkerState

    db = Database()
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not stop["now"]:
            code = proc.poll()
            if code == 0:
                return False
            if code is not None:
                raise _PartFailed(
                    f"The trainer worker exited with code {code} while starting (its messages are above)."
                )
            with db.read_session() as s:
                holder = s.scalar(select(WorkerState.worker_id).where(WorkerState.experiment_id == exp_id))
            if holder and holder.rsplit(":", 2)[-2:-1] == [str(proc.pid)]:
                return True
            time.sleep(0.5)
    finally:
        db.dispose()
    if stop["now"]:
        return True
    raise _PartFailed(f"The trainer worker did not take the experiment's lease within {timeout:.0f} s; stopped it.")


def _wait_teacher(proc: subprocess.Popen, ready: Path, stop: dict[str, bool], timeout: float = TEACHER_START_S) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop["now"]:
        if ready.exists():
            return
        code = proc.poll()
        if code is not None:
            raise _PartFailed(f"The teacher exited with code {code} while starting (its messages are above).")
        time.sleep(0.2)
    if not stop["now"]:
        raise _PartFailed(f"The teacher did not sign in within {timeout:.0f} s; stopped it.")


def _supervise(procs: dict[str, subprocess.Popen], stop: dict[str, bool]) -> str | None:
    """Watch the parts until asked to stop; the message naming the first that failed."""
    while not stop["now"]:
        for name, proc in list(procs.items()):
            code = proc.poll()
            if code is None:
                continue
            if name in ("teacher", "worker") and code == 0:
                procs.pop(name)
                if name == "worker":
                    typer.echo(
                        "Training finished (preflab status says which policy it ships); the server keeps running."
                    )
                continue
            part = {"worker": "trainer worker"}.get(name, name)
            return f"The {part} exited with code {code}; stopped the others."
        time.sleep(0.5)
    return None


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs.values():
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
