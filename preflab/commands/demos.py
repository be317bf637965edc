"""``preflab demos``: collect demonstrations from an expert, import others, inspect a file.

Every command writes or reads the one demo format, ``trainer.types.Demos`` (.npz).
Heavy imports happen inside the commands.
"""

from __future__ import annotations

import json
import shlex
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

demos_app = typer.Typer(
    help="Collect, import and inspect expert demonstrations (for behavioural cloning).", no_args_is_help=True
)


def register(app: typer.Typer) -> None:
    app.add_typer(demos_app, name="demos")


class ImportFormat(StrEnum):
    minari = "minari"
    imitation = "imitation"


def _command() -> str:
    return shlex.join(["preflab", *sys.argv[1:]])


def _check_out(out: Path) -> None:
    if out.suffix != ".npz":
        raise typer.BadParameter(f"{out} must end in .npz (demos are saved as a NumPy archive)", param_hint="--out")
    if out.exists() and out.is_dir():
        raise typer.BadParameter(f"{out} is a directory; give a file name like {out / 'demos.npz'}", param_hint="--out")


def _summary(demos) -> str:
    import numpy as np

    rets = demos.episode_returns()
    lengths = np.diff(np.concatenate([[0], demos.episode_ends]))
    lines = [
        f"env:              {demos.meta.get('env_id') or 'unknown'}",
        f"source:           {demos.meta.get('source', 'unknown')}",
        f"episodes:         {demos.n_episodes}",
        f"steps:            {len(demos.obs)} (episode length {lengths.min()}..{lengths.max()}, mean {lengths.mean():.1f})",
        f"obs dim:          {demos.obs.shape[1]}   action dim: {demos.actions.shape[1]}",
        f"terminals:        {int(demos.terminals.sum())} episodes ended by termination",
    ]
    if demos.meta.get("action_noise"):
        lines.append(
            f"action noise:     {demos.meta['action_noise']:g} of the half range (the expert's own actions recorded)"
        )
    if demos.meta.get("whole_episodes"):
        lines.append(f"fell, left out:   {demos.meta.get('episodes_fell_and_dropped', 0)} episodes")
    if np.all(np.isnan(rets)):
        lines.append("returns:          unknown (the source had no rewards)")
    else:
        lines.append(
            f"returns:          mean {np.nanmean(rets):.1f} ± {np.nanstd(rets):.1f}  (min {np.nanmin(rets):.1f}, max {np.nanmax(rets):.1f})"
        )
    return "\n".join(lines)


@demos_app.command("collect")
def collect(
    expert: Annotated[Path, typer.Option("--expert", help="Expert directory (from `preflab expert train`).")],
    out: Annotated[Path, typer.Option("--out", help="Demo file to write (.npz).")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Full episodes to record.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Episode i is reset with seed+i.")] = 0,
    env: Annotated[str | None, typer.Option("--env", help="Env id (default: the expert's).")] = None,
    stochastic: Annotated[bool, typer.Option("--stochastic", help="Sample actions instead of the mean.")] = False,
    action_noise: Annotated[
        float,
        typer.Option(
            "--action-noise",
            min=0.0,
            max=2.0,
            help="Run the expert's action plus Gaussian noise of this share of the action half range, "
            "recording the expert's own action (DART: the clone sees recoveries). 0: none.",
        ),
    ] = 0.0,
    whole_episodes: Annotated[
        bool,
        typer.Option(
            "--whole-episodes", help="Keep only episodes that reach the time limit (never fell); try more seeds."
        ),
    ] = False,
) -> None:
    """Roll out an expert and save its demonstrations (raw obs, true rewards)."""
    _check_out(out)
    if env is not None:
        from app.contract.envs import env_problem

        if problem := env_problem(env):
            raise typer.BadParameter(problem, param_hint="--env")
    from trainer.demos import collect_demos
    from trainer.experts import read_expert_meta

    try:
        read_expert_meta(expert)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="--expert") from exc
    try:
        demos = collect_demos(
            expert,
            env,
            episodes,
            seed,
            deterministic=not stochastic,
            command=_command(),
            action_noise=action_noise,
            whole_episodes=whole_episodes,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    demos.save(out)
    typer.echo(f"wrote {out}\n{_summary(demos)}")


@demos_app.command("import")
def import_(
    fmt: Annotated[ImportFormat, typer.Option("--format", help="Layout of SRC.")],
    src: Annotated[Path, typer.Argument(help="Minari dataset dir / main_data.hdf5, or imitation .npz / dataset dir.")],
    out: Annotated[Path, typer.Option("--out", help="Demo file to write (.npz).")],
    env: Annotated[
        str | None, typer.Option("--env", help="Env id the demos are for (checked; Minari datasets name their own).")
    ] = None,
) -> None:
    """Convert demonstrations from Minari or imitation into preflab's demo file."""
    _check_out(out)
    from trainer.demos import import_imitation, import_minari
    from trainer.types import DemoFormatError

    if env is not None:
        from app.contract.envs import env_problem

        if problem := env_problem(env):
            raise typer.BadParameter(problem, param_hint="--env")
    try:
        demos = import_minari(src, env) if fmt is ImportFormat.minari else import_imitation(src, env)
    except DemoFormatError as exc:
        raise typer.BadParameter(str(exc), param_hint="SRC") from exc
    demos.meta["command"] = _command()
    demos.save(out)
    typer.echo(f"wrote {out}\n{_summary(demos)}")
    if demos.meta.get("env_id") is None:
        typer.echo("note: the source names no env; pass --env so BC can check the demos against it", err=True)


@demos_app.command("info")
def info(
    file: Annotated[Path, typer.Argument(help="Demo file (.npz).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the provenance as JSON too.")] = False,
) -> None:
    """Show a demo file's episodes, steps, returns and provenance."""
    from trainer.types import DemoFormatError, Demos

    try:
        demos = Demos.load(file)
    except DemoFormatError as exc:
        raise typer.BadParameter(str(exc), param_hint="FILE") from exc
    typer.echo(_summary(demos))
    meta = {k: v for k, v in demos.meta.items() if k not in ("env_id", "source")}
    if as_json:
        typer.echo(json.dumps(meta, indent=2, sort_keys=True))
    else:
        for key in (
            "expert_return",
            "expert_timesteps",
            "seed",
            "deterministic",
            "dataset_id",
            "source_path",
            "command",
            "created_at",
        ):
            if meta.get(key) is not None:
                value = meta[key]
                if isinstance(value, dict) and {"mean", "std"} <= value.keys():
                    value = f"{value['mean']:.1f} ± {value['std']:.1f}"
                typer.echo(f"{key + ':':<18}{value}")
