"""``preflab worker``, ``preflab status``, ``preflab teach``: the trainer side, operated."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import typer

from preflab.commands._common import database, fail


def register(app: typer.Typer) -> None:
    app.command("worker")(worker)
    app.command("status")(status)
    app.command("teach")(teach)


def find_experiment(session: Any, who: str) -> Any:
    """An experiment by name or id, or a message listing what exists."""
    from sqlalchemy import select

    from app.models import Experiment

    exp = session.scalar(select(Experiment).where(Experiment.name == who))
    if exp is None and who.isdigit():
        exp = session.get(Experiment, int(who))
    if exp is None:
        names = ", ".join(session.scalars(select(Experiment.name)).all()) or "none yet"
        fail(f"No experiment {who!r} (experiments: {names}). Create one with `preflab experiment create`.")
    return exp


def worker(
    experiment: str = typer.Option(None, "--experiment", "-e", help="Experiment name or id."),
    all_: bool = typer.Option(False, "--all", help="Train every active experiment (one process each)."),
    max_rounds: int = typer.Option(None, help="Stop after this many complete rounds (a later start goes on)."),
    max_seconds: float = typer.Option(None, help="Stop after this long (for tests and cron)."),
    verbose: bool = typer.Option(True, help="Log each phase."),
) -> None:
    """Run the trainer loop: BC, clips, wait for labels, refit the reward, PPO, repeat."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    if all_ == bool(experiment):
        fail("Give exactly one of --experiment NAME or --all.", code=2)
    if all_:
        _supervise_all(max_seconds)
        return
    from trainer.worker import DiskFullError, ExperimentWorker, LostLeaseError, WorkerLockedError

    with database() as db:
        with db.read_session() as s:
            exp = find_experiment(s, experiment)
            exp_id = exp.id
        try:
            w = ExperimentWorker(db, exp_id)
        except ValueError as exc:
            fail(f"Experiment {experiment!r} has bad settings: {exc}")
        w.max_rounds = max_rounds
        # SIGTERM (docker stop, Ctrl-C in `up`) finishes the current poll/stage boundary.
        signal.signal(signal.SIGTERM, lambda *_: w.stop())
        try:
            w.run(max_seconds=max_seconds)
        except WorkerLockedError as exc:
            fail(str(exc))
        except LostLeaseError as exc:
            fail(f"{exc}; another worker took over, this one stops.")
        except DiskFullError as exc:
            fail(f"The worker stopped: {exc}")
        except KeyboardInterrupt:
            w.stop()


def _supervise_all(max_seconds: float | None) -> None:
    """One child process per active experiment; restart a child that dies."""
    from sqlalchemy import select

    from app.models import Experiment

    children: dict[str, subprocess.Popen] = {}
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    deadline = None if max_seconds is None else time.monotonic() + max_seconds
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            with database() as db, db.read_session() as s:
                names = s.scalars(select(Experiment.name).where(Experiment.status == "active")).all()
            for name in names:
                child = children.get(name)
                if child is None or child.poll() is not None:
                    if child is not None:
                        if child.returncode == 0:
                            continue
                        typer.echo(f"worker for {name!r} exited with {child.returncode}; restarting", err=True)
                    children[name] = subprocess.Popen([sys.executable, "-m", "preflab", "worker", "--experiment", name])
            stop.wait(10)
    except KeyboardInterrupt:
        pass
    finally:
        for child in children.values():
            if child.poll() is None:
                child.terminate()
        for child in children.values():
            try:
                child.wait(30)
            except subprocess.TimeoutExpired:
                child.kill()
        signal.signal(signal.SIGTERM, previous)  # a caller in the same process gets its own back


def status(
    experiment: str = typer.Option(None, "--experiment", "-e", help="Experiment name or id (default: all)."),
) -> None:
    """Show each experiment's worker phase, heartbeat, round, queue and latest metrics."""
    from sqlalchemy import select

    from app.models import Experiment, Metric
    from app.stats import counts, current_round, worker_status

    with database() as db, db.read_session() as s:
        exps = (
            [find_experiment(s, experiment)]
            if experiment
            else s.scalars(select(Experiment).order_by(Experiment.id)).all()
        )
        if not exps:
            typer.echo("No experiments yet: `preflab experiment create --name ... --env Hopper-v5`.")
        for e in exps:
            ws = worker_status(s, e.id)
            if ws.state == "never":
                worker_line = f"no worker has run yet (start one: preflab worker --experiment {e.name})"
            else:
                prog = f" {ws.progress:.0%}" if ws.progress is not None else ""
                hint = (
                    "  (no heartbeat for over a minute: the worker died or hangs; restart it)"
                    if ws.state == "stale"
                    else ""
                )
                worker_line = f"{ws.state}: {ws.phase}{prog} (heartbeat {ws.heartbeat_age_s:.0f} s ago){hint}"
            latest_round = current_round(s, e.id)
            rounds = latest_round.index if latest_round is not None else None
            c = counts(s, e.id)
            typer.echo(f"{e.name} ({e.env_id}, {e.status})")
            typer.echo(f"  worker: {worker_line}")
            typer.echo(
                f"  round {rounds if rounds is not None else '-'}: {c.clips} clips, {c.comparisons} pairs "
                f"({c.open_pairs} open), {c.labels} labels"
            )
            latest: dict[str, tuple[int | None, float]] = {}
            for m in s.scalars(select(Metric).where(Metric.experiment_id == e.id).order_by(Metric.id)):
                latest[m.name] = (m.round_index, m.value)
            for name in ("bc_return", "expert_return", "true_return_mean", "reward_val_acc", "return_corr"):
                if name in latest:
                    r, v = latest[name]
                    where = f" (round {r})" if r is not None else ""
                    typer.echo(f"  {name}: {v:.3f}{where}")
            if "best_round" in latest:  # the policy the finished experiment ships
                best = int(latest["best_round"][1])
                typer.echo(
                    f"  best policy by learned reward: round {best} "
                    f"(get it: preflab policy export --experiment {e.name} --out DIR)"
                )


def teach(
    experiment: str = typer.Option(..., "--experiment", "-e", help="Experiment name or id."),
    teacher: str = typer.Option("oracle", help="B-Pref teacher: oracle, stoc, mistake, skip, myopic, equal."),
    url: str = typer.Option(None, help="Server URL (default http://PREFLAB_HOST:PREFLAB_PORT)."),
    token: str = typer.Option(..., envvar="PREFLAB_TEACHER_TOKEN", help="The teacher's labeller token."),
    admin_token: str = typer.Option(..., envvar="PREFLAB_ADMIN_TOKEN", help="An admin token (to read true rewards)."),
    max_labels: int = typer.Option(None, help="Stop after this many labels."),
    seed: int = typer.Option(0),
    think_seconds: float = typer.Option(0.0, help="Pause before each answer (to watch it at a human pace)."),
    ready_file: Path = typer.Option(
        None, hidden=True, help="Created once both tokens signed in (`preflab up` waits for it)."
    ),
) -> None:
    """Label through the REST API with a synthetic B-Pref teacher (no person needed).

    Signs in with both tokens first: a server that does not answer, a token it refuses
    or an experiment the admin cannot see ends the command with a message and exit 1."""
    from app.settings import get_settings
    from trainer.teacher_client import TeacherClient
    from trainer.teachers import PRESETS

    if teacher not in PRESETS:
        fail(f"Unknown teacher {teacher!r}; choose one of {', '.join(PRESETS)}.", code=2)
    settings = get_settings()
    with database() as db, db.read_session() as s:
        exp_id = find_experiment(s, experiment).id
    base = url or f"http://{settings.host}:{settings.port}"
    _sign_in(base.rstrip("/"), exp_id, token, admin_token)
    if ready_file is not None:
        ready_file.touch()
    client = TeacherClient(
        base,
        exp_id,
        labeller_token=token,
        admin_token=admin_token,
        teacher=teacher,
        data_dir=settings.data_dir,
        seed=seed,
        think_seconds=think_seconds,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        n = client.run(stop, max_labels=max_labels)
    except KeyboardInterrupt:
        n = len(client.submitted)
    typer.echo(f"{teacher} teacher submitted {n} labels")


def _sign_in(base: str, experiment_id: int, token: str, admin_token: str) -> None:
    """Exit 1 with a message unless the server answers, takes the labeller token, and
    shows the experiment to the admin token (the teacher reads true rewards with it)."""
    import httpx

    checks = (
        ("/api/v1/me", token, "the teacher's token (PREFLAB_TEACHER_TOKEN)"),
        (f"/api/v1/experiments/{experiment_id}", admin_token, "the admin token (PREFLAB_ADMIN_TOKEN)"),
    )
    for path, bearer, what in checks:
        try:
            resp = httpx.get(base + path, headers={"Authorization": f"Bearer {bearer}"}, timeout=10)
        except httpx.HTTPError as exc:
            fail(f"The server at {base} does not answer ({exc}); start it (`preflab serve`) or pass --url.")
        if resp.status_code in (401, 403):
            fail(
                f"The server at {base} refuses {what} ({resp.status_code}); issue one with `preflab labeller add` or `rotate`."
            )
        if resp.status_code != 200:
            fail(f"GET {base}{path} with {what} answered {resp.status_code}: {resp.text[:200]}")
