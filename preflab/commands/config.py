"""``preflab config``: the learning settings a run resolves to, and their reference."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from preflab.commands._common import check_env, database, fail, parse_key_values, write_generated

config_app = typer.Typer(help="Learning settings: what a run resolves to, and the reference.", no_args_is_help=True)
DOC = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def register(app: typer.Typer) -> None:
    app.add_typer(config_app, name="config")


@config_app.command("show")
def show(
    env: str = typer.Option(None, "--env", help="Resolve the presets for this env id."),
    experiment: str = typer.Option(None, "--experiment", "-e", help="An experiment's resolved settings (name or id)."),
    sets: list[str] = typer.Option([], "--set", help="Settings on top, KEY=VALUE (repeatable)."),
    preset: str = typer.Option("product", help="product (the default) or baseline (the model's own defaults)."),
) -> None:
    """Print every setting a run would use, as JSON (the run's config.json)."""
    from app.contract.settings import LearningSettings, SettingsError, resolve, text_value

    if (env is None) == (experiment is None):
        fail("Give exactly one of --env ENV or --experiment NAME.", code=2)
    if env is not None:
        check_env(env)
    given = parse_key_values(
        sets, "--set", keys=set(LearningSettings.model_fields) - {"env_id"}, value=text_value, dashes=True
    )
    if experiment is not None:
        from preflab.commands.worker import find_experiment

        with database() as db, db.read_session() as s:
            exp = find_experiment(s, experiment)
            env, given = exp.env_id, {**(exp.config or {}), **given}
    try:
        settings = resolve(env, given, preset=preset)
    except SettingsError as exc:
        fail(str(exc), code=2)
    typer.echo(json.dumps(settings.dump(), indent=2))


@config_app.command("docs")
def docs(
    out: Path = typer.Option(DOC, "--out", help="Where to write the reference."),
    check: bool = typer.Option(False, "--check", help="Exit 1 if the file differs from what would be written."),
) -> None:
    """Write docs/configuration.md from the settings model and the presets."""
    from app.contract.settings import reference_markdown

    write_generated(out, reference_markdown() + "\n", check=check, command="preflab config docs")
