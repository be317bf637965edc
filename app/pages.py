"""HTML pages (Jinja2): sign-in, the experiments list and the labelling page.

Signing in (``/t/<token>`` or the ``/login`` form) starts a server-side browser session
(``app.websession``): the HttpOnly cookie holds only a random id, the session row holds
who is signed in and a CSRF token that every form posts back and the page's API calls
send as ``X-CSRF-Token``. Logout deletes the row. The labelling itself happens in
``static/label.js`` against the REST API; these routes only render the shell.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

import jinja2
from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from markupsafe import Markup, escape
from sqlalchemy import select

from app import websession
from app.api.deps import DatabaseDep
from app.auth import TokenCheck, check_token
from app.contract import keys
from app.db import Database
from app.models import Experiment, Labeller
from app.studies.participants import enrolment

ROOT = Path(__file__).resolve().parent.parent
TEMPLATES_DIR = ROOT / "templates"
STATIC_DIR = ROOT / "static"

router = APIRouter(include_in_schema=False)

# No inline script or style anywhere, so the policy can forbid both: an operator's
# description that slipped past escaping still could not run.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "media-src 'self' blob:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; "
    "form-action 'self'"
)


def static_url(name: str) -> str:
    """``/static/<name>?v=<content hash>``: a new deploy is never served a stale script."""
    path = STATIC_DIR / name
    try:
        version = hashlib.sha1(path.read_bytes()).hexdigest()[:10]
    except OSError:
        version = "missing"
    return f"/static/{name}?v={version}"


def _environment() -> jinja2.Environment:
    # Autoescape on for every template, whatever its suffix: descriptions and names are
    # written by people and must render as text.
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES_DIR),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.globals["static_url"] = static_url
    return env


templates = Jinja2Templates(env=_environment())


def _text(s: str) -> Markup:
    """The key map's text for element content: ``<`` and ``&`` escaped, quotes kept as
    written (as they were when this text stood in the template)."""
    return Markup(str(escape(s)).replace("&#39;", "'").replace("&#34;", '"'))


def _key_view(s: keys.Shortcut) -> dict[str, Any]:
    return {
        "action": s.action,
        "strength": s.strength,
        "aria": s.aria,
        "hint": s.hint,
        "label": _text(s.label),
        "help": _text(s.help),
        "key_list": Markup(s.key_list(lambda part: f"<kbd>{escape(part)}</kbd>")),
    }


def label_page_keys(strength: bool = False) -> dict[str, Any]:
    """``keys`` for ``label.html``, all from ``app.contract.keys.key_map(strength)``: ``help``
    (the help table, in map order), ``answers`` (the answer buttons, left to right), ``by``
    (an entry by its answer or action, for the playback buttons), ``script`` (label.js's
    JSON), ``rates`` (the playback speeds) and ``strength`` (whether the page asks how much)."""
    return {
        "help": [_key_view(s) for s in keys.key_map(strength)],
        "answers": [_key_view(s) for s in keys.answer_row(strength)],
        "by": {answer: _key_view(s) for answer, s in keys.by_action(strength).items()},
        "script": keys.for_script(strength),
        "rates": {"speeds": list(keys.PLAYBACK_RATES), "normal": keys.NORMAL_RATE},
        "normal_rate": keys.rate_text(keys.NORMAL_RATE),
        "strength": strength,
    }


def ensure_csrf(request: Request) -> str:
    """The CSRF token this browser's forms must post back (the session's, or before
    sign-in the login form's, created on first use)."""
    return websession.csrf_token(request)


def csrf_ok(request: Request, submitted: str | None) -> bool:
    return websession.csrf_matches(request, submitted)


def safe_next(target: str | None) -> str:
    """Only same-site paths: ``next=//evil.example`` or ``https://...`` go to ``/``."""
    if target and target.startswith("/") and not target.startswith("//") and "\\" not in target:
        return target
    return "/"


def check_sign_in(database: Database, token: str | None) -> TokenCheck:
    """Whether ``token`` may sign in; the labeller is detached so its fields outlive the session."""
    with database.read_session() as session:
        check = check_token(session, token, database.settings)
        # The read session's closing rollback would expire the loaded attributes.
        session.expunge_all()
    return check


def current_labeller(request: Request, database: Database) -> Labeller | None:
    """The labeller of this browser's honoured session (revoked, expired: None)."""
    signed_in = websession.current(request)
    if signed_in is None:
        if websession.SESSION_COOKIE in request.cookies:
            websession.sign_out(request)  # clears a cookie that no longer opens anything
        return None
    with database.read_session() as session:
        labeller = session.get(Labeller, signed_in.labeller_id)
        session.expunge_all()
    return labeller


def render(request: Request, name: str, context: dict[str, Any], status_code: int = 200) -> Response:
    response = templates.TemplateResponse(request, name, {"csrf_token": ensure_csrf(request), **context}, status_code)
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Frame-Options"] = "DENY"
    response.headers["Referrer-Policy"] = "same-origin"
    response.headers["X-Content-Type-Options"] = "nosniff"
    # Pages carry the CSRF token and who is signed in: never cache them.
    response.headers["Cache-Control"] = "no-store"
    return response


def to_login(request: Request) -> RedirectResponse:
    return RedirectResponse(f"/login?next={quote(request.url.path)}", status_code=303)


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str = "/") -> Response:
    return render(request, "login.html", {"error": None, "name": "", "next": safe_next(next), "labeller": None})


@router.post("/login", response_class=HTMLResponse)
def login_submit(
    request: Request,
    database: DatabaseDep,
    name: Annotated[str, Form(max_length=200)] = "",
    token: Annotated[str, Form(max_length=500)] = "",
    csrf: Annotated[str, Form(max_length=200)] = "",
    next: Annotated[str, Form(max_length=500)] = "/",
) -> Response:
    context: dict[str, Any] = {"name": name, "next": safe_next(next), "labeller": None}
    if not csrf_ok(request, csrf):
        # Usually a login page left open after its browser dropped the form's cookie.
        context["error"] = "This form expired. Please enter your name and token again."
        return render(request, "login.html", context, status_code=400)
    check = check_sign_in(database, token.strip())
    named = check.labeller is not None and check.labeller.name.casefold() == name.strip().casefold()
    if check.ok and named:
        websession.sign_in(request, check.labeller)  # type: ignore[arg-type]
        return RedirectResponse(safe_next(next), status_code=303)
    if check.problem == "expired" and named:
        context["error"] = "That token has expired. Ask the operator for a new sign-in link."
    else:
        context["error"] = (
            "That name and token do not match an active labeller. Check both, or ask the operator for a new link."
        )
    return render(request, "login.html", context, status_code=401)


@router.get("/t/{token}")
def token_link(request: Request, token: str, database: DatabaseDep, next: str = "/") -> Response:
    """The link an operator sends a labeller: signs in, then redirects so the token leaves the address bar."""
    check = check_sign_in(database, token)
    if check.ok:
        websession.sign_in(request, check.labeller)  # type: ignore[arg-type]
        response: Response = RedirectResponse(safe_next(next), status_code=303)
    else:
        websession.sign_out(request)  # a dead link signs nobody in, not even who was before
        if check.problem == "expired":
            error = "This sign-in link has expired. Ask the operator for a new one."
        else:
            error = "This sign-in link is not valid (it may have been replaced). Ask the operator for a new one, or sign in with your name and token."
        response = render(
            request, "login.html", {"error": error, "name": "", "next": "/", "labeller": None}, status_code=401
        )
    # The token is in this URL: do not leak it to anything the next page loads.
    response.headers["Referrer-Policy"] = "no-referrer"
    return response


@router.post("/logout")
def logout(request: Request, csrf: Annotated[str, Form(max_length=200)] = "") -> Response:
    """Ends the session: its row is deleted, so a copy of the cookie opens nothing either."""
    if not csrf_ok(request, csrf):
        return RedirectResponse("/", status_code=303)
    websession.sign_out(request)
    return RedirectResponse("/login", status_code=303)


def _visible_experiments(database: Database, labeller: Labeller) -> list[Experiment]:
    """Active experiments, newest first (admins also see paused and done ones)."""
    query = select(Experiment).order_by(Experiment.created_at.desc(), Experiment.id.desc())
    if labeller.role != "admin":
        query = query.where(Experiment.status == "active")
    with database.read_session() as session:
        experiments = list(session.scalars(query))
        session.expunge_all()
    return experiments


@router.get("/", response_class=HTMLResponse)
def experiments_page(request: Request, database: DatabaseDep) -> Response:
    labeller = current_labeller(request, database)
    if labeller is None:
        return to_login(request)
    if (study := enrolment(database, labeller.id)) is not None:
        return RedirectResponse(study.path, status_code=303)  # a participant sees their study only
    experiments = _visible_experiments(database, labeller)
    if len(experiments) == 1 and experiments[0].status == "active":
        return RedirectResponse(f"/label/{experiments[0].id}", status_code=303)
    return render(request, "experiments.html", {"labeller": labeller, "experiments": experiments})


@router.get("/label/{experiment_id}", response_class=HTMLResponse)
def label_page(request: Request, experiment_id: int, database: DatabaseDep) -> Response:
    labeller = current_labeller(request, database)
    if labeller is None:
        return to_login(request)
    study = enrolment(database, labeller.id)
    if study is not None and (study.experiment_id != experiment_id or not study.may_label):
        # Before consent, once done, or when closed, the study link says what to do.
        return RedirectResponse(study.path, status_code=303)
    with database.read_session() as session:
        experiment = session.get(Experiment, experiment_id)
        session.expunge_all()
    if experiment is None or (experiment.status != "active" and labeller.role != "admin"):
        return render(
            request,
            "message.html",
            {
                "labeller": labeller,
                "title": "No such experiment",
                "message": f"Experiment {experiment_id} does not exist or is not taking labels now.",
            },
            status_code=404,
        )
    context = {"labeller": labeller, "experiment": experiment, "keys": label_page_keys(experiment.preference_strength)}
    return render(request, "label.html", {**context, "study_path": study.path if study else None})
