"""``preflab labeller``: add labellers (prints their token and sign-in link), list, rotate,
deactivate, and how well they label an experiment (``quality``)."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING

import typer

from preflab.commands._common import api_fields, database, fail, server_url

if TYPE_CHECKING:  # for annotations only: the commands import the server's modules when they run
    from sqlalchemy.orm import Session

    from app.models import Labeller

labeller_app = typer.Typer(help="Labellers and their sign-in tokens.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(labeller_app, name="labeller")


def _find(session: Session, who: str) -> Labeller:
    from sqlalchemy import select

    from app.models import Labeller

    labeller = session.scalar(select(Labeller).where(Labeller.name == who))
    if labeller is None and who.isdigit():
        labeller = session.get(Labeller, int(who))
    if labeller is None:
        fail(f"No labeller named or numbered {who!r}; see `preflab labeller list`.")
    return labeller


def _show_token(name: str, token: str, base_url: str | None, expires: dt.datetime | None) -> None:
    typer.echo(f"token for {name}: {token}")
    typer.echo(f"sign-in link:  {server_url(base_url)}/t/{token}")
    typer.echo(f"It works until {_when(expires)}; it is shown only now (only its hash is stored).")


def _when(moment: dt.datetime | None) -> str:
    """A token's end as the operator reads it (never: PREFLAB_TOKEN_TTL_DAYS=0)."""
    return "it is rotated (tokens never expire)" if moment is None else f"{moment:%Y-%m-%d %H:%M} UTC"


@labeller_app.command("add")
def add(
    name: str = typer.Argument(..., help="Unique name, e.g. alice."),
    admin: bool = typer.Option(False, "--admin", help="May use the admin API (experiments, clips, export)."),
    base_url: str = typer.Option(None, help="Server address for the link (default http://PREFLAB_HOST:PREFLAB_PORT)."),
) -> None:
    """Create a labeller and print their token and sign-in link (a name the API would
    refuse, ``app.api.schemas.LabellerCreate``, is refused here too)."""
    from sqlalchemy import select

    from app.api.schemas import LabellerCreate
    from app.auth import create_labeller
    from app.models import Labeller

    api_fields(LabellerCreate, {"name": "NAME"}, name=name, role="admin" if admin else "labeller")
    with database() as db, db.session() as s:
        if s.scalar(select(Labeller.id).where(Labeller.name == name)) is not None:
            fail(f"A labeller named {name!r} exists; pick another name or `preflab labeller rotate {name}`.")
        labeller, token = create_labeller(s, name, role="admin" if admin else "labeller")
        expires = labeller.token_expires_at
    _show_token(name, token, base_url, expires)


@labeller_app.command("list")
def list_() -> None:
    """List labellers (id, name, role, active)."""
    from sqlalchemy import select

    from app.models import Labeller

    with database() as db, db.read_session() as s:
        rows = s.scalars(select(Labeller).order_by(Labeller.id)).all()
        for lab in rows:
            end = lab.token_expires_at
            until = "token never expires" if end is None else f"token until {end:%Y-%m-%d %H:%M} UTC"
            typer.echo(
                f"{lab.id:>4}  {lab.name:<24} {lab.role:<9} {'active' if lab.active else 'inactive':<8}  {until}"
            )
        if not rows:
            typer.echo("No labellers yet: `preflab labeller add NAME`.")


@labeller_app.command("rotate")
def rotate(
    who: str = typer.Argument(..., help="Name or id."),
    base_url: str = typer.Option(None, help="Server address for the link."),
) -> None:
    """Give a labeller a new token (the old one stops working)."""
    from app.auth import rotate_token

    with database() as db, db.session() as s:
        labeller = _find(s, who)
        token = rotate_token(s, labeller)
        name, expires = labeller.name, labeller.token_expires_at
    _show_token(name, token, base_url, expires)


@labeller_app.command("deactivate")
def deactivate(who: str = typer.Argument(..., help="Name or id.")) -> None:
    """Revoke a labeller's access (their labels stay)."""
    with database() as db, db.session() as s:
        labeller = _find(s, who)
        labeller.active = False
        name = labeller.name
    typer.echo(f"{name} can no longer sign in (undo with `preflab labeller activate {name}`).")


@labeller_app.command("activate")
def activate(who: str = typer.Argument(..., help="Name or id.")) -> None:
    """Let a deactivated labeller sign in again (with their current token)."""
    with database() as db, db.session() as s:
        labeller = _find(s, who)
        labeller.active = True
        name = labeller.name
    typer.echo(f"{name} is active again.")


def _num(value: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if value is None else fmt.format(value)


@labeller_app.command("quality")
def quality(experiment: str = typer.Option(..., "--experiment", "-e", help="Experiment name or id.")) -> None:
    """How well each labeller labels an experiment (app/quality.py; the same numbers as
    GET /api/v1/experiments/{id}/labellers/quality), flagged ones marked."""
    from app.experiment_config import experiment_settings
    from app.quality import RULE, experiment_quality, fit_weight
    from preflab.commands.worker import find_experiment

    with database() as db, db.read_session() as s:
        exp = find_experiment(s, experiment)
        q = experiment_quality(s, exp.id)
        settings = experiment_settings(exp)
    typer.echo(
        f"{'labeller':<20} {'labels':>6} {'gold':>9} {'agree':>6} {'kappa':>6} {'median':>8} {'reliab':>6} "
        f"{'weight':>6}  flag"
    )
    for r in q.labellers:
        gold = f"{r.gold_correct}/{r.gold_answered}"
        median = _num(r.median_response_ms, "{:.0f}ms")
        typer.echo(
            f"{r.name[:20]:<20} {r.labels:>6} {gold:>9} {_num(r.agreement):>6} {_num(r.kappa_mean):>6} "
            f"{median:>8} {r.reliability:>6.2f} {fit_weight(r, settings):>6.2f}  {'FLAGGED: ' + (r.flag_reason or '') if r.flagged else ''}"
        )
    if not q.labellers:
        typer.echo(f"No labels in {exp.name!r} yet.")
    typer.echo(f"Krippendorff's alpha: {_num(q.alpha, '{:.3f}')} over {q.alpha_pairs} pairs with two or more answers")
    typer.echo(RULE)
