"""``preflab gold``: mark pairs gold with their known answer, unmark them, list them (app/gold.py)."""

from __future__ import annotations

from typing import Any

import typer

from preflab.commands._common import database, fail
from preflab.commands.worker import find_experiment

gold_app = typer.Typer(
    help="Gold pairs: comparisons with a known answer, mixed into every labeller's queue to measure them.",
    no_args_is_help=True,
)

EXPERIMENT = typer.Option(..., "--experiment", "-e", help="Experiment name or id.")


def register(app: typer.Typer) -> None:
    app.add_typer(gold_app, name="gold")


def _comparison(session: Any, experiment: str, comparison_id: int) -> Any:
    from app.models import Comparison

    exp = find_experiment(session, experiment)
    comparison = session.get(Comparison, comparison_id)
    if comparison is None or comparison.experiment_id != exp.id:
        fail(f"No comparison {comparison_id} in experiment {exp.name!r}; see `preflab gold list -e {exp.name} --all`.")
    return comparison


def _describe(c: Any) -> str:
    from app.gold import better_clip

    if not c.is_gold:
        return f"comparison {c.id} (clips {c.clip_a_id}, {c.clip_b_id}): not gold"
    answer = "equal" if c.gold_answer == "equal" else f"clip {better_clip(c)} is better"
    return f"comparison {c.id} (clips {c.clip_a_id}, {c.clip_b_id}): gold, {answer}; {c.labels_done} answers"


@gold_app.command("set")
def set_(
    comparison: int = typer.Argument(..., help="Comparison id (GET /api/v1/experiments/{id}/comparisons)."),
    experiment: str = EXPERIMENT,
    better: int = typer.Option(None, "--better", help="The clip id that is better."),
    equal: bool = typer.Option(False, "--equal", help="Neither clip is better."),
) -> None:
    """Make a pair gold with its known answer (or change the answer); its labels stay."""
    from app.gold import GoldError, mark_gold

    with database() as db, db.session() as s:
        c = _comparison(s, experiment, comparison)
        try:
            mark_gold(s, c, better, equal)
        except GoldError as exc:
            fail(f"Not marked: {exc}.")
        typer.echo(_describe(c))


@gold_app.command("unset")
def unset(
    comparison: int = typer.Argument(..., help="Comparison id."),
    experiment: str = EXPERIMENT,
) -> None:
    """Make a gold pair an ordinary one again; its labels stay."""
    from app.gold import unmark_gold

    with database() as db, db.session() as s:
        c = _comparison(s, experiment, comparison)
        if c.is_gold:
            unmark_gold(s, c)
        typer.echo(_describe(c))


@gold_app.command("list")
def list_(
    experiment: str = EXPERIMENT,
    all_: bool = typer.Option(False, "--all", help="Every comparison, not only the gold ones."),
) -> None:
    """The experiment's gold pairs with their known answers (--all: every pair)."""
    from sqlalchemy import select

    from app.models import Comparison

    with database() as db, db.read_session() as s:
        exp = find_experiment(s, experiment)
        query = select(Comparison).where(Comparison.experiment_id == exp.id).order_by(Comparison.id)
        if not all_:
            query = query.where(Comparison.is_gold == True)  # noqa: E712
        rows = s.scalars(query).all()
        for c in rows:
            typer.echo(_describe(c))
        if not rows:
            typer.echo(f"No gold pairs in {exp.name!r}: `preflab gold set -e {exp.name} COMPARISON --better CLIP`.")
