"""``preflab experiment``: create and list experiments."""

from __future__ import annotations

import json
from typing import Any

import typer

from preflab.commands._common import database, fail

experiment_app = typer.Typer(help="Experiments: the task labellers judge and the trainer's settings.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(experiment_app, name="experiment")


def parse_config(config: str | None, sets: list[str]) -> dict[str, Any]:
    """--config JSON, then each --set key=value on top (value read as JSON when it parses: 3, true, [1,2])."""
    result: dict[str, Any] = {}
    if config:
        try:
            result = json.loads(config)
        except json.JSONDecodeError as exc:
            fail(f"--config is not valid JSON ({exc.msg} at character {exc.pos}): {config!r}")
        if not isinstance(result, dict):
            fail('--config must be a JSON object, e.g. \'{"segment_seconds": 1.5}\'')
    for item in sets:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            fail(f"--set wants key=value, got {item!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        result[key.strip()] = value
    return result


@experiment_app.command("create")
def create(
    name: str = typer.Option(..., "--name", help="Unique name."),
    env: str = typer.Option(..., "--env", help="Gymnasium env id, e.g. Hopper-v5."),
    description: str = typer.Option("", "--description", help="The task as labellers read it."),
    config: str = typer.Option(None, "--config", help="Config as a JSON object."),
    sets: list[str] = typer.Option([], "--set", help="Config key=value (repeatable)."),
) -> None:
    """Create an experiment and print its id."""
    from sqlalchemy import select

    from app.models import Experiment

    from app.contract.settings import experiment_problem

    cfg = parse_config(config, sets)
    if problem := experiment_problem(env, cfg):
        fail(f"Bad --config/--set: {problem}")
    with database() as db, db.session() as s:
        if s.scalar(select(Experiment.id).where(Experiment.name == name)) is not None:
            fail(f"An experiment named {name!r} exists; see `preflab experiment list`.")
        exp = Experiment(name=name, env_id=env, description=description, config=cfg)
        s.add(exp)
        s.flush()
        exp_id = exp.id
    typer.echo(f"experiment {exp_id}: {name} ({env})")


@experiment_app.command("list")
def list_() -> None:
    """List experiments with their label counts."""
    from sqlalchemy import func, select

    from app.models import Comparison, Experiment, Label

    with database() as db, db.read_session() as s:
        labels = dict(s.execute(select(Label.experiment_id, func.count()).group_by(Label.experiment_id)).all())
        pairs = dict(s.execute(select(Comparison.experiment_id, func.count()).group_by(Comparison.experiment_id)).all())
        rows = s.scalars(select(Experiment).order_by(Experiment.id)).all()
        for e in rows:
            typer.echo(f"{e.id:>4}  {e.name:<24} {e.env_id:<14} {e.status:<7} pairs={pairs.get(e.id, 0)} labels={labels.get(e.id, 0)}")
        if not rows:
            typer.echo("No experiments yet: `preflab experiment create --name ... --env Hopper-v5`.")
