"""The operator's gold page: watch an experiment's pairs and mark them gold with their known answer.

``GET /experiments/{id}/gold`` lists the gold pairs, then the newest ordinary ones (a page
of ``PAGE`` at a time), each with its two clips side by side (clip A left, clip B right,
as stored: this is the operator's view, not a labeller's) and buttons: *A is better*,
*B is better*, *Equal*, and for a gold pair *Not gold*. Each button posts a plain form
(``POST /experiments/{id}/gold``, with the session's CSRF token); the rules are
app/gold.py's, as for the API and ``preflab gold``. No script; unlike the dashboard the
page does not reload itself, so a choice is never lost to a reload.

Admins only, signed in with the session cookie, like the dashboard.
"""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from sqlalchemy import func, select

from app.api.deps import DatabaseDep
from app.gold import GoldError, mark_gold, unmark_gold
from app.models import GOLD_ANSWERS, Comparison, Experiment, Labeller
from app.pages import csrf_ok, current_labeller, render, to_login

router = APIRouter(include_in_schema=False)

PAGE = 20
ACTIONS = (*GOLD_ANSWERS, "ordinary")


def _refuse(request: Request, labeller: Labeller, title: str, message: str, status_code: int) -> Response:
    return render(request, "message.html", {"labeller": labeller, "title": title, "message": message}, status_code)


def _admin(request: Request, database: Any) -> Labeller | Response:
    labeller = current_labeller(request, database)
    if labeller is None:
        return to_login(request)
    if labeller.role != "admin":
        return _refuse(request, labeller, "Operators only", "Gold pairs are set by admins.", 403)
    return labeller


def _media(path: str) -> str:
    return "/media/" + quote(path, safe="/")


@router.get("/experiments/{experiment_id}/gold", response_class=HTMLResponse)
def gold_page(
    request: Request,
    experiment_id: int,
    database: DatabaseDep,
    offset: int = Query(0, ge=0, le=10_000_000, description="Skip this many ordinary pairs (newest first)."),
    done: int | None = Query(None, ge=1, le=2**62, description="The pair just changed (shown in a note)."),
) -> Response:
    """The experiment's gold pairs, then its newest ordinary pairs, with buttons to set the answer."""
    who = _admin(request, database)
    if isinstance(who, Response):
        return who
    with database.read_session() as session:
        experiment = session.get(Experiment, experiment_id)
        if experiment is None:
            return _refuse(request, who, "No such experiment", f"Experiment {experiment_id} does not exist.", 404)
        mine = Comparison.experiment_id == experiment_id
        gold = list(session.scalars(select(Comparison).where(mine, Comparison.is_gold == True).order_by(Comparison.id)))  # noqa: E712
        ordinary_where = (mine, Comparison.is_gold == False)  # noqa: E712
        n_ordinary = int(session.scalar(select(func.count()).select_from(Comparison).where(*ordinary_where)) or 0)
        ordinary = list(
            session.scalars(
                select(Comparison).where(*ordinary_where).order_by(Comparison.id.desc()).offset(offset).limit(PAGE)
            )
        )
        rows = [
            {
                "c": c,
                "a_url": _media(c.clip_a.video_path),
                "b_url": _media(c.clip_b.video_path),
            }
            for c in gold + ordinary
        ]
        session.expunge_all()
    context = {
        "labeller": who,
        "experiment": experiment,
        "rows": rows,
        "n_gold": len(gold),
        "n_ordinary": n_ordinary,
        "offset": offset,
        "page": PAGE,
        "done": done,
    }
    return render(request, "gold.html", context)


@router.post("/experiments/{experiment_id}/gold")
def gold_set(
    request: Request,
    experiment_id: int,
    database: DatabaseDep,
    comparison_id: Annotated[int, Form(ge=1, le=2**62)],
    answer: Annotated[str, Form(max_length=20)],
    csrf: Annotated[str, Form(max_length=200)] = "",
    offset: Annotated[int, Form(ge=0, le=10_000_000)] = 0,
) -> Response:
    """Mark a pair gold with the answer pressed (or make it ordinary again), then back to the page."""
    who = _admin(request, database)
    if isinstance(who, Response):
        return who
    if not csrf_ok(request, csrf):
        return _refuse(request, who, "Form expired", "Reload the gold page and press the button again.", 403)
    if answer not in ACTIONS:
        return _refuse(request, who, "Unknown answer", f"{answer!r} is not one of {', '.join(ACTIONS)}.", 422)
    with database.session() as session:
        comparison = session.get(Comparison, comparison_id)
        if comparison is None or comparison.experiment_id != experiment_id:
            message = f"Experiment {experiment_id} has no comparison {comparison_id}."
            return _refuse(request, who, "No such pair", message, 404)
        try:
            if answer == "ordinary":
                unmark_gold(session, comparison)
            else:
                better = {"clip_a": comparison.clip_a_id, "clip_b": comparison.clip_b_id}.get(answer)
                mark_gold(session, comparison, better, equal=answer == "equal")
        except GoldError as exc:  # not reachable from the page's own buttons; kept for hand-made posts
            return _refuse(request, who, "Not marked", str(exc), 422)
    target = f"/experiments/{experiment_id}/gold?offset={offset}&done={comparison_id}#pair-{comparison_id}"
    return RedirectResponse(target, status_code=303)
