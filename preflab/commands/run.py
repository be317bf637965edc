"""``preflab run``: the learning loop in one process, labelled by a synthetic teacher, no
database. It runs the product's preset (``app/contract/presets.toml``) unless told
otherwise; ``--set KEY=VALUE`` changes any setting (``preflab config show`` lists them).
Heavy imports happen inside the command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from preflab.commands._common import number, parse_key_values


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run(
        out: Annotated[
            Path, typer.Option("--out", help="Run directory: metrics.csv, labels, checkpoints (resumes if it exists).")
        ],
        env: Annotated[str, typer.Option("--env", help="Gymnasium MuJoCo env id.")] = "Hopper-v5",
        demos: Annotated[
            Path | None, typer.Option("--demos", help="Demo file (.npz); default: the bundled demos of --env.")
        ] = None,
        teacher: Annotated[
            str, typer.Option("--teacher", help="Synthetic labeller: oracle, stoc, mistake, skip, myopic, equal.")
        ] = "oracle",
        teacher_param: Annotated[
            list[str], typer.Option("--teacher-param", help="Override a teacher knob, KEY=VALUE (repeatable).")
        ] = [],
        labels: Annotated[int | None, typer.Option("--labels", min=1, help="Label budget (default 500).")] = None,
        steps: Annotated[
            int | None, typer.Option("--steps", min=1, help="PPO step budget (default 1,000,000).")
        ] = None,
        rounds: Annotated[
            int | None, typer.Option("--rounds", min=1, help="Label → reward fit → PPO rounds (default 10).")
        ] = None,
        seed: Annotated[int, typer.Option("--seed")] = 0,
        method: Annotated[
            str, typer.Option("--method", help="bc_pref | pref_only | bc_only | true_reward.")
        ] = "bc_pref",
        sets: Annotated[
            list[str], typer.Option("--set", help="Any other setting, KEY=VALUE (repeatable; `preflab config show`).")
        ] = [],
        preset: Annotated[
            str,
            typer.Option(
                "--preset", help="product: the env's product defaults; baseline: the model's own (the grid's)."
            ),
        ] = "product",
        until_round: Annotated[
            int | None,
            typer.Option(
                "--until-round",
                min=0,
                help="Stop after this round (a cheap look at the first rounds); "
                "the same command without it continues the run.",
            ),
        ] = None,
    ) -> None:
        """Train from demos + synthetic preferences in-process; write metrics per round."""
        from app.contract.envs import env_problem
        from app.contract.settings import LearningSettings, SettingsError, resolve, text_value

        if problem := env_problem(env):
            raise typer.BadParameter(problem, param_hint="--env")
        if demos is not None and not demos.is_file():
            raise typer.BadParameter(f"demo file {demos} does not exist", param_hint="--demos")
        from trainer.run import run as run_loop
        from trainer.teachers import make_teacher
        from trainer.types import DemoFormatError, Demos, check_env_dims

        params = parse_key_values(
            teacher_param, "--teacher-param", example="eps_mistake=0.2", value=number, empty_key=True
        )
        given = parse_key_values(
            sets, "--set", keys=set(LearningSettings.model_fields) - {"env_id"}, value=text_value, dashes=True
        )
        given.update(teacher=teacher, teacher_params=params, seed=seed, method=method)
        given.update({k: v for k, v in (("labels", labels), ("steps", steps), ("rounds", rounds)) if v is not None})
        if demos is not None:
            try:  # before anything trains
                loaded = Demos.load(demos)
                check_env_dims(loaded.obs, loaded.actions, env, str(demos))
            except DemoFormatError as exc:
                raise typer.BadParameter(str(exc), param_hint="--demos") from None
            given["demos"] = str(demos.resolve())
        try:
            make_teacher(teacher, **params)
            config = resolve(env, given, preset=preset)
        except (SettingsError, ValueError) as exc:
            raise typer.BadParameter(str(exc)) from None
        if not config.demos:
            from preflab.commands._common import default_demos

            try:
                default_demos(env)  # with a progress bar, where the env's demos are made at first use
            except FileNotFoundError as exc:
                raise typer.BadParameter(f"{exc}; or pass --demos FILE", param_hint="--env") from None
        try:
            metrics = run_loop(config, out, log=lambda line: typer.echo(line), until_round=until_round)
        except (DemoFormatError, FileNotFoundError, RuntimeError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(code=1) from None
        except OSError as exc:
            from preflab.commands._common import exit_if_disk_full

            exit_if_disk_full(exc, out, "run the same command again: it resumes after the last complete round")
            raise
        typer.echo(f"metrics: {metrics}")
