"""The participant's side of a study link: ``/s/<slug>`` and its consent form.

``GET /s/<slug>?<participant param>=ID`` checks the id, makes or finds the participant
(``participants.join``; new ones are rate limited) and signs the browser in as their
labeller, then sends them to their next step. Without the id, a browser already signed in
as a participant of this study goes on where it was (the labelling page comes back here
when the quota is met). The steps, in order:

- done (``completed_at`` set, or the quota met now): the completion code, or a redirect
  to the completion URL; every later visit shows the same;
- study closed: a page saying so (410); its experiment paused or done: a page saying
  to come back later (503);
- not consented: the instructions and the consent form (``POST /s/<slug>/consent``);
- otherwise: the experiment's labelling page.

Refusals are pages with a status a platform can log: 404 unknown link, 400 a missing or
malformed id, 410 closed, 429 too many new participants (with ``Retry-After``).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app import websession
from app.api.deps import DatabaseDep
from app.db import Database
from app.models import Experiment, Labeller, Participant, Study
from app.pages import csrf_ok, render
from app.studies import participants as p
from app.studies.quota import mark_completed, usable_labels
from app.studies.ratelimit import limiter_for

router = APIRouter(include_in_schema=False)


def _message(
    request: Request, title: str, message: str, status_code: int, headers: dict[str, str] | None = None
) -> Response:
    response = render(
        request, "study_message.html", {"labeller": None, "title": title, "message": message}, status_code
    )
    response.headers.update(headers or {})
    return response


def _not_found(request: Request) -> Response:
    return _message(
        request,
        "Study link not found",
        "This study link does not exist. Check that you opened the whole link from the study platform.",
        404,
    )


def _closed(request: Request) -> Response:
    return _message(
        request,
        "This study is closed",
        "This study is not taking participants or answers any more. Please return to the study platform.",
        410,
    )


def _signed_in_here(request: Request, database: Database, study: Study) -> Participant | None:
    """The participant of ``study`` this browser is signed in as, if any."""
    signed_in = websession.current(request)
    if signed_in is None:
        return None
    with database.read_session() as session:
        participant = p.participant_of(session, signed_in.labeller_id)
        session.expunge_all()
    return participant if participant is not None and participant.study_id == study.id else None


def _client(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def _ids(request: Request, study: Study) -> tuple[str | None, str | None, str | None]:
    """(participant id, platform study id, platform session id) from the query; ParticipantIdError if bad."""
    values: list[str | None] = []
    for param, required in ((study.participant_param, True), (study.study_param, False), (study.session_param, False)):
        if param is None:
            values.append(None)
            continue
        given = request.query_params.getlist(param)
        if len(given) > 1:
            raise p.ParticipantIdError(f"This link has {param} more than once; open it from the study platform again.")
        values.append(p.check_external_id(given[0] if given else None, param, required=required))
    return values[0], values[1], values[2]


@router.get("/s/{slug}", response_class=HTMLResponse)
def study_link(request: Request, slug: str, database: DatabaseDep) -> Response:
    """The link posted on the study platform."""
    study = p.find_study(database, slug)
    if study is None:
        return _not_found(request)
    here = _signed_in_here(request, database, study)
    if here is not None and study.participant_param not in request.query_params:
        return _next_step(request, database, study, here.id)
    try:
        external_id, external_study, external_session = _ids(request, study)
    except p.ParticipantIdError as exc:
        return _message(request, "This link is incomplete", str(exc), 400)
    assert external_id is not None  # required: _ids raised otherwise
    with database.read_session() as session:
        known = p.find_participant(session, study.id, external_id) is not None
    if not known:
        if study.status != "open":
            return _closed(request)
        wait, which = limiter_for(request.app).admit(_client(request), study.id)
        if wait > 0:
            seconds = max(1, math.ceil(wait))
            whose = "from your network" if which == "address" else "in this study"
            return _message(
                request,
                "Too many people are starting at once",
                f"Too many participants started {whose} in the last minute. Please wait {seconds} seconds "
                "and open the link again.",
                429,
                {"Retry-After": str(seconds)},
            )
    joined = p.join(database, study, external_id, external_study, external_session)
    if not joined.labeller.active:
        websession.sign_out(request)
        return _message(
            request, "Your participation has ended", "The operator has ended your participation in this study.", 403
        )
    if here is None or here.id != joined.participant.id:
        websession.sign_in(request, joined.labeller)
    response = _next_step(request, database, study, joined.participant.id)
    # The participant id is in this URL: do not pass it on to what the next page loads.
    response.headers["Referrer-Policy"] = "no-referrer"
    return response


def _next_step(
    request: Request, database: Database, study: Study, participant_id: int, error: str | None = None
) -> Response:
    with database.read_session() as session:
        participant = session.get_one(Participant, participant_id)
        experiment = session.get_one(Experiment, study.experiment_id)
        labeller = session.get_one(Labeller, participant.labeller_id)
        done = participant.completed_at is not None
        met = not done and usable_labels(session, labeller.id, study.experiment_id) >= study.quota
        session.expunge_all()
    if met:
        with database.session() as session:
            mark_completed(session, participant.id)
        done = True
    if done:
        return _completion(request, study, labeller)
    if study.status != "open":
        return _closed(request)
    if experiment.status != "active":
        return _message(
            request,
            "The study is paused",
            "The study is not taking answers just now. Please open the link again in a few minutes.",
            503,
            {"Retry-After": "120"},
        )
    if participant.consented_at is None:
        context: dict[str, Any] = {"labeller": labeller, "study": study, "experiment": experiment, "error": error}
        return render(request, "study_consent.html", context, 400 if error else 200)
    return RedirectResponse(f"/label/{study.experiment_id}", status_code=303)


def _completion(request: Request, study: Study, labeller: Labeller) -> Response:
    target = p.completion_target(study)
    if target is not None:
        return RedirectResponse(target, status_code=303)
    return render(request, "study_done.html", {"labeller": labeller, "study": study})


@router.post("/s/{slug}/consent", response_class=HTMLResponse)
def give_consent(
    request: Request,
    slug: str,
    database: DatabaseDep,
    csrf: Annotated[str, Form(max_length=200)] = "",
    agree: Annotated[str, Form(max_length=10)] = "",
) -> Response:
    """The consent form: records the consent, then on to the labelling page."""
    study = p.find_study(database, slug)
    if study is None:
        return _not_found(request)
    here = _signed_in_here(request, database, study)
    if here is None:
        return _message(
            request,
            "Please open the study link again",
            "Your browser is not signed in to this study (its session may have ended). Open the study "
            "link from the study platform again.",
            400,
        )
    if not csrf_ok(request, csrf):
        return _message(
            request, "This form expired", "This form expired. Open the study link from the study platform again.", 400
        )
    if agree != "yes":  # the form again: no consent without the box ticked
        return _next_step(request, database, study, here.id, error="Tick the box to say you agree, or close this page.")
    if study.status == "open":
        p.consent(database, here.id)
    return _next_step(request, database, study, here.id)
