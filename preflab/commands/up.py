"""``preflab up``: the embedded default. One command on a fresh machine: SQLite in the data
dir, a Hopper-v5 experiment from the bundled demos, an operator and a labeller token, the
labelling server and the trainer worker (and optionally a synthetic teacher)."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import typer

from preflab.commands._common import database, fail

DEFAULT_DESCRIPTION = "Hop forward as fast as possible without falling over."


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

    from app.auth import create_labeller, rotate_token
    from app.models import Labeller

    path = data_dir / "tokens.json"
    tokens: dict[str, str] = json.loads(path.read_text()) if path.exists() else {}
    with db.session() as s:
        for name, role in names:
            row = s.scalar(select(Labeller).where(Labeller.name == name))
            if row is None:
                _, tokens[name] = create_labeller(s, name, role=role)
            elif name not in tokens:
                tokens[name] = rotate_token(s, row)  # the token file was lost: issue a new one
    path.write_text(json.dumps(tokens, indent=2))
    path.chmod(0o600)
    return tokens


def up(
    experiment: str = typer.Option("hopper", help="Experiment to create (if missing) and train."),
    env: str = typer.Option("Hopper-v5", help="Env of a newly created experiment (needs bundled demos or --demos)."),
    demos: Path = typer.Option(None, help="Demo file for a new experiment (default: the bundled demos of --env)."),
    description: str = typer.Option(DEFAULT_DESCRIPTION, help="Task description for a new experiment."),
    teacher: str = typer.Option(None, help="Let a synthetic teacher label (oracle, stoc, mistake, ...)."),
    host: str = typer.Option(None, help="Listen address (default PREFLAB_HOST)."),
    port: int = typer.Option(None, help="Port (default PREFLAB_PORT)."),
    worker: bool = typer.Option(True, help="Start the trainer worker."),
    set_: list[str] = typer.Option([], "--set", help="Trainer setting key=value for a new experiment."),
) -> None:
    """Run everything locally: database, experiment, tokens, server, worker (and teacher)."""
    from sqlalchemy import select

    from app.db import upgrade
    from app.models import Experiment
    from app.settings import get_settings
    from preflab.commands.experiment import parse_config

    settings = get_settings()
    data_dir = settings.data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    host = host or settings.host
    port = port or settings.port
    secret = _secret(data_dir)
    try:
        upgrade(settings.resolved_database_url)
    except Exception as exc:
        fail(f"Could not prepare the database: {exc}\nCheck PREFLAB_DATABASE_URL.")

    with database() as db:
        with db.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == experiment))
            if exp is None:
                config = parse_config(None, set_)
                if demos is not None:
                    if not demos.exists():
                        fail(f"--demos {demos} does not exist; make one with `preflab demos collect`.")
                    from trainer.types import DemoFormatError, Demos, check_env_dims

                    try:  # before anything starts: BC would otherwise fail minutes later
                        loaded = Demos.load(demos)
                        check_env_dims(loaded.obs, loaded.actions, env, str(demos))
                    except DemoFormatError as exc:
                        fail(f"--demos: {exc}")
                    config["demos"] = str(demos.resolve())
                else:
                    from trainer.demos import bundled_demos_path

                    try:
                        bundled_demos_path(env)
                    except Exception as exc:
                        fail(f"{exc}\nPass --demos FILE (see `preflab demos collect`).")
                from app.contract.settings import experiment_problem

                if problem := experiment_problem(env, config):
                    fail(f"Bad --set: {problem}")
                exp = Experiment(name=experiment, env_id=env, description=description, config=config)
                s.add(exp)
                s.flush()
                typer.echo(f"Created experiment {experiment!r} ({env}).")
            exp_id = exp.id
        names = [("operator", "admin"), ("labeller", "labeller")]
        if teacher:
            names.append((f"teacher-{teacher}", "labeller"))
        tokens = _tokens(db, data_dir, names)

    env_vars = dict(os.environ)
    env_vars.update(
        PREFLAB_DATA_DIR=str(data_dir),
        PREFLAB_DATABASE_URL=settings.resolved_database_url,
        PREFLAB_SECRET=secret,
        PREFLAB_HOST=host,
        PREFLAB_PORT=str(port),
        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
    )
    py = [sys.executable, "-m", "preflab"]
    procs: dict[str, subprocess.Popen] = {}
    procs["server"] = subprocess.Popen(py + ["serve", "--host", host, "--port", str(port), "--no-upgrade", "--log-level", "warning"], env=env_vars)
    base = f"http://{host}:{port}"
    if not _wait_http(base + "/healthz", procs["server"]):
        _stop(procs)
        fail(f"The server did not start on {base}; is the port taken? Try --port.")
    if worker:
        procs["worker"] = subprocess.Popen(py + ["worker", "--experiment", experiment], env=env_vars)
    if teacher:
        teach_env = dict(env_vars, PREFLAB_TEACHER_TOKEN=tokens[f"teacher-{teacher}"], PREFLAB_ADMIN_TOKEN=tokens["operator"])
        procs["teacher"] = subprocess.Popen(py + ["teach", "--experiment", experiment, "--teacher", teacher, "--url", base], env=teach_env)

    typer.echo("")
    typer.secho("preflab is up.", bold=True)
    typer.echo(f"  Label clips:    {base}/t/{tokens['labeller']}")
    typer.echo(f"  Dashboard:      {base}/t/{tokens['operator']}?next=/experiments/{exp_id}/dashboard")
    typer.echo(f"  API docs:       {base}/docs   (admin token in {data_dir / 'tokens.json'})")
    typer.echo(f"  Status:         preflab status --experiment {experiment}")
    typer.echo("  The first clips appear once behavioural cloning and the first rollouts finish. Ctrl-C stops.")
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    try:
        while not stop["now"]:
            for name, proc in list(procs.items()):
                code = proc.poll()
                if code is not None:
                    if name in ("teacher", "worker") and code == 0:
                        procs.pop(name)
                        if name == "worker":
                            typer.echo("Training finished (preflab status says which policy it ships); the server keeps running.")
                        continue
                    typer.secho(f"The {name} exited with code {code}; stopping.", fg="red", err=True)
                    stop["now"] = True
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        _stop(procs)


def _wait_http(url: str, proc: subprocess.Popen, timeout: float = 60) -> bool:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return False


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs.values():
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
