"""``preflab experiment``: create and list experiments."""

from __future__ import annotations

import json
from typing import Any

import typer

from preflab.commands._common import api_fields, check_env, database, fail

experiment_app = typer.Typer(
    help="Experiments: the task labellers judge and the trainer's settings.", no_args_is_help=True
)


def register(app: typer.Typer) -> None:
    app.add_typer(experiment_app, name="experiment")


def parse_config(config: str | None, sets: list[str]) -> dict[str, Any]:
    """--config JSON, then each --set key=value on top, its value read as the other
    commands read one (``app.contract.settings.text_value``: a switch from true/false/yes/
    no, else JSON where it parses: 3, 1e-4, [1,2], else the text)."""
    from app.contract.settings import text_value

    result: dict[str, Any] = {}
    if config:
        try:
            result = json.loads(config)
        except json.JSONDecodeError as exc:
            fail(f"--config is not valid JSON ({exc.msg} at character {exc.pos}): {config[:200]!r}")
        except RecursionError:
            fail("--config is nested too deeply to be a config")
        if not isinstance(result, dict):
            fail("--config must be a JSON object, e.g. '{\"segment_seconds\": 1.5}'")
    for item in sets:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            fail(f"--set wants key=value, got {item!r}")
        try:
            result[key] = text_value(key, raw)
        except ValueError as exc:
            fail(f"--set {item!r}: {exc}")
        except RecursionError:
            fail(f"--set {item[:60]!r}…: the value is nested too deeply")
    return result


EXPERIMENT_OPTIONS = {"name": "--name", "env_id": "--env", "description": "--description", "config": "--config/--set"}


def check_new_experiment(
    name: str, env_id: str, description: str, config: dict[str, Any], options: dict[str, str] | None = None
) -> None:
    """Exit non-zero with a message unless the API would create this experiment: its
    body rules (``ExperimentCreate``), then the env (``app.contract.envs.env_problem``),
    then the settings (``experiment_problem``). ``options`` names each field's option."""
    from app.api.schemas import ExperimentCreate
    from app.contract.settings import experiment_problem

    options = {**EXPERIMENT_OPTIONS, **(options or {})}
    api_fields(ExperimentCreate, options, name=name, env_id=env_id, description=description, config=config)
    check_env(env_id, options["env_id"])
    if problem := experiment_problem(env_id, config):
        fail(f"Bad {options['config']}: {problem}")


@experiment_app.command("create")
def create(
    name: str = typer.Option(..., "--name", help="Unique name."),
    env: str = typer.Option(..., "--env", help="Gymnasium env id, e.g. Hopper-v5."),
    description: str = typer.Option("", "--description", help="The task as labellers read it."),
    config: str = typer.Option(None, "--config", help="Config as a JSON object."),
    sets: list[str] = typer.Option([], "--set", help="Config key=value (repeatable)."),
) -> None:
    """Create an experiment and print its id.

    Refused, with nothing stored, whatever ``POST /api/v1/experiments`` refuses: the
    same body checks and model (``app.api.schemas.ExperimentCreate``), an env preflab
    does not train, and settings the worker would refuse."""
    from sqlalchemy import select

    from app.models import Experiment

    cfg = parse_config(config, sets)
    check_new_experiment(name, env, description, cfg)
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
            typer.echo(
                f"{e.id:>4}  {e.name:<24} {e.env_id:<14} {e.status:<7} pairs={pairs.get(e.id, 0)} labels={labels.get(e.id, 0)}"
            )
        if not rows:
            typer.echo("No experiments yet: `preflab experiment create --name ... --env Hopper-v5`.")
