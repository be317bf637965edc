"""``preflab bench``: the paper's comparison as a resumable grid (the package ``trainer.bench``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from preflab.commands._common import parse_key_values

bench_app = typer.Typer(help="Benchmarks: the paper's comparison grid and its report.", no_args_is_help=True)

DEFAULT_OUT = Path("benchmarks/results/paper")
QUICK_OUT = Path("benchmarks/out/paper-quick")
RESULTS = DEFAULT_OUT.parent
"""Every grid ``preflab bench report`` reads, each in its own folder with its report."""
INDEX = Path("docs/results.md")
"""The results index; the env pages go in the folder beside it (``docs/results/``)."""


def default_out(env_id: str, quick: bool = False) -> Path:
    """Where a grid's results go: Hopper's (the headline) in benchmarks/results/paper, any
    other env's beside it (benchmarks/results/paper-humanoid-v5)."""
    base = QUICK_OUT if quick else DEFAULT_OUT
    return base if env_id == "Hopper-v5" else base.with_name(f"{base.name}-{env_id.lower()}")


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")


def _split(value: str | None, cast: Any = str) -> tuple[Any, ...] | None:
    if value is None:
        return None
    items = [v.strip() for v in value.split(",") if v.strip()]
    try:
        return tuple(cast(v) for v in items)
    except ValueError:
        raise typer.BadParameter(f"{value!r} is not a comma-separated list of numbers") from None


def _parse_set(items: list[str]) -> dict[str, Any]:
    """``--set`` items as setting overrides (VALUE read as JSON where it parses); the
    settings model checks them when the grid makes its cells."""
    from app.contract.settings import LearningSettings, text_value

    return parse_key_values(items, "--set", keys=set(LearningSettings.model_fields), value=text_value, dashes=True)


@bench_app.command("paper")
def paper(
    out: Annotated[Path | None, typer.Option("--out", help="Results directory (resumes if it exists).")] = None,
    env: Annotated[
        str | None,
        typer.Option("--env", help="Environment, e.g. Humanoid-v5 (default Hopper-v5; its demos must be bundled)."),
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help="A small grid that finishes in a few minutes.")] = False,
    jobs: Annotated[
        int, typer.Option("--jobs", min=1, help="Cells run side by side on this machine's own Ray (one core each).")
    ] = 1,
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            envvar="RAY_ADDRESS",
            help="Run the cells on this Ray cluster (host:port of its head) instead of a local Ray; --jobs is then unused.",
        ),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            "--methods",
            help="Comma-separated: default,bc_only,bc_pref,pref_only,imitation,true_reward (trainer/bench/grid_methods.toml).",
        ),
    ] = None,
    regimes: Annotated[str | None, typer.Option("--regimes", help="Demo regimes: few,some,bundled.")] = None,
    teachers: Annotated[str | None, typer.Option("--teachers", help="Synthetic teachers: oracle,mistake.")] = None,
    seeds: Annotated[str | None, typer.Option("--seeds", help="Comma-separated seeds, e.g. 0,1,2.")] = None,
    labels: Annotated[int | None, typer.Option("--labels", min=1, help="Headline label budget.")] = None,
    sweep: Annotated[
        str | None, typer.Option("--sweep", help="Other label budgets for the sweep methods ('' for none).")
    ] = None,
    sweep_methods: Annotated[
        str | None,
        typer.Option(
            "--sweep-methods", help="Methods the label sweep runs (default default,pref_only,bc_pref,imitation)."
        ),
    ] = None,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="PPO env steps per run.")] = None,
    rounds: Annotated[int | None, typer.Option("--rounds", min=1, help="Rounds per run.")] = None,
    eval_episodes: Annotated[int | None, typer.Option("--eval-episodes", min=1, help="Evaluation episodes.")] = None,
    set_: Annotated[
        list[str], typer.Option("--set", help="A `preflab run` setting for every cell, KEY=VALUE (repeatable).")
    ] = [],
    doc: Annotated[
        Path | None, typer.Option("--doc", help="Report to write (default OUT/report.md, its figures in OUT/figures).")
    ] = None,
    path: Annotated[
        str | None,
        typer.Option("--path", help="in-process (default) or product: server + worker + the teacher over REST."),
    ] = None,
    pace: Annotated[
        float | None, typer.Option("--pace", min=0.0, help="Product path: seconds the teacher takes per answer.")
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List the cells that would run, run nothing.")] = False,
    setup_peer: Annotated[
        bool, typer.Option("--setup-peer", help="Build the imitation peer's own venv first if it is missing (~2 GB).")
    ] = False,
) -> None:
    """Run (or resume) the paper's comparison grid, then write the report.

    The imitation peer runs in its own virtual environment; without it (see --setup-peer)
    its cells are skipped and the report says so.
    """
    from dataclasses import replace
    from subprocess import CalledProcessError

    from trainer.bench.grid import GridSpec, quick_spec
    from trainer.bench.on_ray import NoCluster, RayMissing
    from trainer.bench.report import report_path, write_report
    from trainer.bench.runner import peer_available, run_grid
    from trainer.bench.runner import setup_peer as build_peer

    spec = quick_spec() if quick else GridSpec()
    changes: dict[str, Any] = {}
    for name, value in (
        ("env_id", env),
        ("methods", _split(methods)),
        ("regimes", _split(regimes)),
        ("teachers", _split(teachers)),
        ("seeds", _split(seeds, int)),
        ("sweep", _split(sweep, int)),
        ("sweep_methods", _split(sweep_methods)),
        ("labels", labels),
        ("steps", steps),
        ("rounds", rounds),
        ("eval_episodes", eval_episodes),
        ("path", path),
        ("teacher_pace", pace),
    ):
        if value is not None:
            changes[name] = value
    if set_:
        changes["overrides"] = {**spec.overrides, **_parse_set(set_)}
    spec = replace(spec, **changes)
    try:
        spec.check()
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if env is not None:
        from preflab.commands._common import default_demos
        from trainer.demos import default_demos_problem

        if problem := default_demos_problem(env):
            raise typer.BadParameter(problem, param_hint="--env")
        if not dry_run:
            default_demos(env)  # once here, not in each cell, where the env's demos are made at first use
    root = out if out is not None else default_out(spec.env_id, quick)
    if setup_peer and "imitation" in spec.methods and not peer_available() and not dry_run:
        try:
            build_peer(log=typer.echo)
        except CalledProcessError:
            typer.secho("building the imitation peer failed; see the output above", fg="red", err=True)
            raise typer.Exit(1) from None
    try:
        results = run_grid(spec, root, jobs=jobs, address=address, log=typer.echo, dry_run=dry_run)
    except NoCluster as exc:
        raise typer.BadParameter(str(exc), param_hint="--address") from None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--out") from None
    except RayMissing as exc:
        typer.secho(str(exc), fg="red", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    if dry_run:
        return
    written = write_report(root, doc if doc is not None else report_path(root))
    failed = [r for r in results if r.status == "failed"]
    typer.echo(f"report: {written}")
    typer.echo(f"tables: {root / 'summary.csv'}, {root / 'rounds.csv'}")
    if not quick:
        typer.echo(f"the env pages ({INDEX.with_suffix('')}/) follow with `preflab bench report`")
    if failed:
        typer.secho(f"{len(failed)} cell(s) failed; see their run.log; rerun to retry them", fg="red", err=True)
        raise typer.Exit(1)


@bench_app.command("report")
def report(
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Results directory of `preflab bench paper` (default: every grid under benchmarks/results)."
        ),
    ] = None,
    doc: Annotated[
        Path | None,
        typer.Option(
            "--doc",
            help="With --out: the report to write (default OUT/report.md). Without: the index (default "
            "docs/results.md; the env pages go in the folder of its name, docs/results/).",
        ),
    ] = None,
) -> None:
    """Rewrite the reports from the CSV files of the grids (finished cells only).

    Without --out: every grid under benchmarks/results gets its full report beside its data
    (benchmarks/results/GRID/report.md, figures in GRID/figures/), each env a short page
    (docs/results/hopper-v5.md: the default against its baselines), docs/results.md
    links them all, and benchmarks/headline.json holds every row."""
    from trainer.bench.pages import write_results
    from trainer.bench.report import report_path, write_report

    if out is not None:
        if not (out / "grid.json").exists():
            raise typer.BadParameter(f"{out} holds no grid (no grid.json); run `preflab bench paper --out {out}` first",
                                     param_hint="--out")  # fmt: skip
        typer.echo(f"report: {write_report(out, doc if doc is not None else report_path(out))}")
        return
    if not list(RESULTS.glob("*/grid.json")):
        raise typer.BadParameter(f"{RESULTS} holds no grid (no */grid.json); run `preflab bench paper` first",
                                 param_hint="--out")  # fmt: skip
    # headline.json beside the grids it summarises (benchmarks/ from the repo root), never elsewhere.
    written = write_results(RESULTS, doc if doc is not None else INDEX, RESULTS.parent / "headline.json")
    for path in written[:-1]:
        typer.echo(f"report: {path}")
    typer.echo(f"headline: {written[-1]}")
