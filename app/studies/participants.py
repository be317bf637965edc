"""Participants of a study: their platform id checked, their labeller made or found.

A participant is known by (study, external id): the same id twice in one study finds the
same labeller; the same id in another study is another participant. Their labeller is an
ordinary ``labeller`` row (role ``labeller``) named ``s<study id>-<external id>``, whose
token is never shown to anyone: the study link and the browser session are their only
way in.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from urllib.parse import quote

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth import create_labeller
from app.db import Database
from app.models import Labeller, Participant, Study, utcnow
from app.studies.quota import participant_stmt

MAX_EXTERNAL_ID = 64
# Prolific ids are 24 hex digits, MTurk worker ids upper-case letters and digits; this
# admits both and keeps ids safe to show, store and put in a file name.
_EXTERNAL_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_SLUG = re.compile(r"[A-Za-z0-9_-]{16,64}")
CODE_PLACEHOLDER = "{code}"


class ParticipantIdError(ValueError):
    """A participant id (or the platform's study or session id) the link cannot take."""


def check_external_id(value: str | None, param: str, *, required: bool) -> str | None:
    """``value`` if it is a usable id, None if absent and not required, else ParticipantIdError."""
    if value is None or value == "":
        if required:
            raise ParticipantIdError(
                f"This link needs your participant id in its {param} parameter. "
                "Open the study from the study platform's page, not from a copied address."
            )
        return None
    if len(value) > MAX_EXTERNAL_ID:
        raise ParticipantIdError(f"The {param} in this link is longer than {MAX_EXTERNAL_ID} characters.")
    if not _EXTERNAL_ID.fullmatch(value):
        raise ParticipantIdError(
            f"The {param} in this link is not a valid id (letters, digits, '_', '.' and '-' only, "
            "starting with a letter or digit)."
        )
    return value


def plausible_slug(slug: str) -> bool:
    return _SLUG.fullmatch(slug) is not None


def find_study(database: Database, slug: str) -> Study | None:
    if not plausible_slug(slug):
        return None
    with database.read_session() as session:
        study = session.scalar(select(Study).where(Study.slug == slug))
        session.expunge_all()
    return study


@dataclass(frozen=True, slots=True)
class Joined:
    participant: Participant
    labeller: Labeller
    created: bool


def find_participant(session: Session, study_id: int, external_id: str) -> Participant | None:
    return session.scalar(
        select(Participant).where(Participant.study_id == study_id, Participant.external_id == external_id)
    )


def participant_of(session: Session, labeller_id: int) -> Participant | None:
    return session.scalar(select(Participant).where(Participant.labeller_id == labeller_id))


def study_experiment(session: Session, labeller_id: int) -> int | None:
    """The experiment of the study this labeller is a participant of (None: not a participant)."""
    return session.scalar(
        select(Study.experiment_id)
        .join(Participant, Participant.study_id == Study.id)
        .where(Participant.labeller_id == labeller_id)
    )


def _labeller_name(session: Session, study_id: int, external_id: str) -> str:
    name = f"s{study_id}-{external_id}"
    if session.scalar(select(Labeller.id).where(Labeller.name == name)) is None:
        return name
    # An operator's labeller already has that name: add a number until it is free.
    k = 2
    while session.scalar(select(Labeller.id).where(Labeller.name == f"{name}-{k}")) is not None:
        k += 1
    return f"{name}-{k}"


def join(
    database: Database,
    study: Study,
    external_id: str,
    external_study_id: str | None,
    external_session_id: str | None,
) -> Joined:
    """The participant ``external_id`` of ``study``, made with their labeller if new.

    Two first visits at once (a double click): on SQLite the write lock orders them; on
    PostgreSQL the loser's insert hits the unique key and it finds the winner's row."""
    for _ in range(2):
        try:
            with database.session() as session:
                participant = find_participant(session, study.id, external_id)
                created = participant is None
                if participant is None:
                    labeller, _token = create_labeller(session, _labeller_name(session, study.id, external_id))
                    participant = Participant(
                        study_id=study.id,
                        labeller_id=labeller.id,
                        external_id=external_id,
                        external_study_id=external_study_id,
                        external_session_id=external_session_id,
                    )
                    session.add(participant)
                    session.flush()
                else:
                    labeller = session.get_one(Labeller, participant.labeller_id)
                session.expunge_all()
                return Joined(participant, labeller, created)
        except IntegrityError:
            continue
    raise RuntimeError(f"could not make or find participant {external_id!r} of study {study.id}")


def consent(database: Database, participant_id: int) -> None:
    """Record the consent (the first time; a repeat keeps it)."""
    with database.session() as session:
        participant = session.get_one(Participant, participant_id, with_for_update=True)
        if participant.consented_at is None:
            participant.consented_at = utcnow()


def completion_target(study: Study) -> str | None:
    """Where a participant who is done is sent: the completion URL with ``{code}`` replaced
    by the completion code (URL-encoded), or None when the study shows the code instead."""
    if not study.completion_url:
        return None
    return study.completion_url.replace(CODE_PLACEHOLDER, quote(study.completion_code or "", safe=""))


@dataclass(frozen=True, slots=True)
class Enrolment:
    """A labeller's place in a study, as the pages need it."""

    participant_id: int
    study_id: int
    experiment_id: int
    path: str  # the study link, /s/<slug>
    consented: bool
    completed: bool
    study_open: bool

    @property
    def may_label(self) -> bool:
        return self.consented and not self.completed and self.study_open


def enrolment(database: Database, labeller_id: int) -> Enrolment | None:
    """The study this labeller is a participant of, or None for every other labeller."""
    with database.read_engine.connect() as conn:
        row = conn.execute(participant_stmt(), {"labeller_id": labeller_id}).first()
    if row is None:
        return None
    pid, sid, eid, slug, _quota, status, consented_at, completed_at = row
    return Enrolment(pid, sid, eid, f"/s/{slug}", consented_at is not None, completed_at is not None, status == "open")
