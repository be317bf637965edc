"""Request and response bodies of the REST API, kept apart from the tables (app/models.py).

Naming: ``XCreate`` is what a client sends, ``XPublic`` what it gets back, ``XsPublic``
a list ``{data, count}``.
"""

from __future__ import annotations

import datetime as dt
import re
from pathlib import PurePosixPath
from typing import Any, Literal, get_args

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator, model_validator

from app.contract.choices import check_strength
from app.contract.envs import env_problem
from app.models import CHOICES, EXPERIMENT_STATUSES, ROLES, STRENGTHS

Choice = Literal["left", "right", "equal", "cant_tell", "skip"]
Strength = Literal["much", "slightly"]
Role = Literal["admin", "labeller"]
Status = Literal["active", "paused", "done"]
assert set(get_args(Choice)) == set(CHOICES)
assert set(get_args(Strength)) == set(STRENGTHS)
assert set(get_args(Role)) == set(ROLES)
assert set(get_args(Status)) == set(EXPERIMENT_STATUSES)

MAX_BULK = 10_000

_NO_CONTROL = r"^[^\x00-\x1f]+$"
_NAME = Field(min_length=1, max_length=100, pattern=_NO_CONTROL)
# PostgreSQL's text cannot hold a NUL byte (SQLite's can): a string that would reach a
# text column refuses it here, as a 422 on both backends, rather than a 500 on one.
_NO_NUL = r"^[^\x00]*$"


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- me / labellers -------------------------------------------------------------------


class MePublic(_Out):
    id: int
    name: str
    role: str


class LabellerCreate(BaseModel):
    name: str = _NAME
    role: Role = "labeller"


class LabellerUpdate(BaseModel):
    active: bool | None = None
    role: Role | None = None


class LabellerPublic(_Out):
    id: int
    name: str
    role: str
    active: bool
    created_at: dt.datetime
    token_expires_at: dt.datetime | None = Field(
        default=None,
        description="When the token and its sign-in link stop working (PREFLAB_TOKEN_TTL_DAYS); null: never.",
    )


class LabellerWithToken(LabellerPublic):
    token: str = Field(description="Shown once: store it now. Sign in with /t/<token>.")


class LabellersPublic(BaseModel):
    data: list[LabellerPublic]
    count: int


# --- experiments ----------------------------------------------------------------------


class ExperimentCreate(BaseModel):
    name: str = _NAME
    env_id: str = Field(min_length=1, max_length=100, pattern=_NO_CONTROL, examples=["Hopper-v5"])
    description: str = Field(
        default="", max_length=10_000, pattern=_NO_NUL, description="The task, as labellers read it."
    )
    config: dict[str, Any] = Field(default_factory=dict)

    @field_validator("env_id")
    @classmethod
    def _known_env(cls, env_id: str) -> str:
        if problem := env_problem(env_id):
            raise ValueError(problem)
        return env_id


class ExperimentUpdate(BaseModel):
    description: str | None = Field(default=None, max_length=10_000, pattern=_NO_NUL)
    status: Status | None = None
    config: dict[str, Any] | None = None


class ExperimentPublic(_Out):
    id: int
    name: str
    env_id: str
    description: str
    status: str
    created_at: dt.datetime
    preference_strength: bool = Field(
        default=False,
        description="Whether a left/right answer may say how much better (a label's strength: much or slightly).",
    )


class ExperimentDetail(ExperimentPublic):
    config: dict[str, Any]


class ExperimentsPublic(BaseModel):
    data: list[ExperimentPublic]
    count: int


# --- clips ----------------------------------------------------------------------------

_DRIVE = re.compile(r"^[A-Za-z]:")


def check_relative_path(value: str) -> str:
    """A path under the data dir: relative, forward slashes, no ``..``; returned normalised."""
    if not value or "\x00" in value or "\\" in value:
        raise ValueError("must be a non-empty path with forward slashes, relative to the data dir")
    if value.startswith("/") or _DRIVE.match(value):
        raise ValueError(f"{value!r} is absolute; give it relative to the data dir (e.g. clips/r0/c1.mp4)")
    parts = PurePosixPath(value).parts
    if any(p == ".." for p in parts):
        raise ValueError(f"{value!r} contains '..'; paths may not leave the data dir")
    normal = "/".join(p for p in parts if p != ".")
    if not normal:
        raise ValueError("path names no file")
    return normal


class ClipCreate(BaseModel):
    key: str = Field(
        min_length=1, max_length=200, pattern=_NO_NUL, description="Idempotency key chosen by the producer."
    )
    video_path: str = Field(max_length=500, description="MP4, relative to the data dir.")
    segment_path: str | None = Field(default=None, max_length=500, description="NPZ, relative to the data dir.")
    n_steps: int = Field(ge=1, le=1_000_000)
    fps: float = Field(gt=0, le=1000)
    true_return: float | None = None
    round_index: int | None = Field(default=None, ge=0)
    info: dict[str, Any] = Field(default_factory=dict)

    @field_validator("video_path")
    @classmethod
    def _video(cls, v: str) -> str:
        return check_relative_path(v)

    @field_validator("segment_path")
    @classmethod
    def _segment(cls, v: str | None) -> str | None:
        return None if v is None else check_relative_path(v)


class ClipsCreate(BaseModel):
    clips: list[ClipCreate] = Field(max_length=MAX_BULK)


class ClipPublic(_Out):
    id: int
    experiment_id: int
    key: str
    video_path: str
    segment_path: str | None
    n_steps: int
    fps: float
    true_return: float | None
    round_index: int | None = None
    info: dict[str, Any]
    created_at: dt.datetime


class ClipsPublic(BaseModel):
    data: list[ClipPublic]
    count: int = Field(description="All clips matching, not only this page.")


class ClipsInserted(BaseModel):
    data: list[ClipPublic] = Field(description="One per clip sent, in order (existing ones as stored).")
    count: int
    created: int = Field(description="How many were new.")


# --- comparisons ----------------------------------------------------------------------


class Gold(BaseModel):
    """A gold pair's known answer (app/gold.py): which clip is better, or that they are equal."""

    better_clip_id: int | None = Field(default=None, description="The better clip; null when they are equal.")
    equal: bool = Field(default=False, description="True: neither clip is better.")

    @model_validator(mode="after")
    def _one_answer(self) -> Gold:
        if self.equal == (self.better_clip_id is not None):
            raise ValueError("give the better clip (better_clip_id) or equal: true, exactly one of them")
        return self


class ComparisonCreate(BaseModel):
    clip_a_id: int
    clip_b_id: int
    priority: float = 0.0
    labels_wanted: int = Field(default=1, ge=1, le=100)
    is_gold: bool = Field(default=False, description="Implied by gold; true needs gold (the known answer).")
    gold: Gold | None = Field(default=None, description="Make the new pair a gold pair with this known answer.")
    round_index: int | None = Field(default=None, ge=0)

    @model_validator(mode="after")
    def _distinct(self) -> ComparisonCreate:
        if self.clip_a_id == self.clip_b_id:
            raise ValueError(f"clip_a_id and clip_b_id are both {self.clip_a_id}; a pair needs two clips")
        if self.is_gold and self.gold is None:
            raise ValueError("a gold pair needs its known answer: gold: {better_clip_id: ID} or gold: {equal: true}")
        better = self.gold.better_clip_id if self.gold else None
        if better is not None and better not in (self.clip_a_id, self.clip_b_id):
            raise ValueError(f"gold.better_clip_id {better} is neither clip_a_id nor clip_b_id")
        return self


class ComparisonsCreate(BaseModel):
    comparisons: list[ComparisonCreate] = Field(max_length=MAX_BULK)


class ComparisonPublic(_Out):
    id: int
    experiment_id: int
    clip_a_id: int
    clip_b_id: int
    priority: float
    labels_wanted: int
    labels_done: int
    is_gold: bool
    gold: Gold | None = Field(default=None, description="The known answer of a gold pair; null for others.")
    round_index: int | None = None
    created_at: dt.datetime


class ComparisonsPublic(BaseModel):
    data: list[ComparisonPublic]
    count: int


class ComparisonsInserted(BaseModel):
    data: list[ComparisonPublic]
    count: int
    created: int


# --- labelling ------------------------------------------------------------------------


class ClipView(BaseModel):
    clip_id: int
    url: str
    n_steps: int
    fps: float
    duration_s: float


class AssignmentPublic(BaseModel):
    assignment_id: int
    comparison_id: int
    experiment_id: int
    expires_at: dt.datetime
    left: ClipView
    right: ClipView


class Progress(BaseModel):
    labelled_today: int = Field(description="Your answers (not skips) in this experiment since 00:00 UTC.")
    labelled_total: int = Field(description="Your answers (not skips) in this experiment.")
    queue_remaining: int = Field(description="Pairs you could still be given (your open ones included).")
    quota_remaining: int | None = Field(
        default=None,
        description="Study participants only: usable labels (left, right, equal) still to give; 0 once done or "
        "when the study is closed (the page then goes back to the study link). Null for other labellers.",
    )


class NextPublic(BaseModel):
    assignment: AssignmentPublic | None
    progress: Progress


class QueuePublic(BaseModel):
    assignments: list[AssignmentPublic]
    progress: Progress


_STRENGTH = Field(
    default=None,
    description="Left or right only, where the experiment asks how much better (its preference_strength "
    "setting): much (a hard target) or slightly (the soft target slight_preference_target). Null: not said.",
)


class _Answer(BaseModel):
    choice: Choice
    strength: Strength | None = _STRENGTH

    @model_validator(mode="after")
    def _strength_fits(self) -> _Answer:
        check_strength(self.choice, self.strength)  # a ValueError is FastAPI's 422
        return self


class LabelCreate(_Answer):
    assignment_id: int
    response_ms: int | None = Field(default=None, ge=0, le=86_400_000)
    answered_at: AwareDatetime | None = Field(
        default=None,
        description="When the labeller answered, by the client's clock, with a time zone; stored beside the "
        "server's created_at (they differ for an answer sent after the client was offline).",
    )


class LabelUpdate(_Answer):
    response_ms: int | None = Field(default=None, ge=0, le=86_400_000)


class LabelPublic(_Out):
    id: int
    comparison_id: int
    experiment_id: int
    left_clip_id: int
    right_clip_id: int
    chosen_clip_id: int | None
    choice: str
    strength: str | None = None
    response_ms: int | None
    created_at: dt.datetime
    updated_at: dt.datetime
    answered_at: dt.datetime | None = None


class LabelsPublic(BaseModel):
    data: list[LabelPublic]
    count: int


class Problem(BaseModel):
    """A refusal: what is wrong and what to do."""

    detail: str


# Answers documented in the OpenAPI schema of the routes they apply to (a route adds its
# own: 404, 409, 410...; 422 is FastAPI's own, listed on every route with input).
EVERY_ROUTE: dict[int | str, dict[str, Any]] = {
    401: {
        "model": Problem,
        "description": "No credentials, or a token or session that is unknown, revoked or expired.",
    },
    503: {
        "model": Problem,
        "description": "The database is unavailable; nothing was changed. Retry after `Retry-After` seconds.",
    },
}
ADMIN_ONLY: dict[int | str, dict[str, Any]] = {
    403: {"model": Problem, "description": "The caller is a labeller; admins only."}
}


class LabelRefused(BaseModel):
    """A refused answer, change or undo."""

    detail: str = Field(description="What was refused and what to do.")
    code: str | None = Field(
        default=None,
        description="Where a client can act on it: `experiment_paused` (send it again once the "
        "experiment is active), `experiment_done` (it will never be taken).",
    )


class UndoPublic(BaseModel):
    undone: int
    assignment: AssignmentPublic


# --- studies (app/studies/) -----------------------------------------------------------

_PARAM_NAME = r"^[A-Za-z_][A-Za-z0-9_]{0,63}$"
_STUDY_TEXT = Field(default="", max_length=20_000, pattern=_NO_NUL)
_CODE = Field(
    default=None,
    min_length=1,
    max_length=100,
    pattern=r"^[^\x00-\x20]+$",
    description="What a participant who is done is shown (and what replaces {code} in completion_url).",
)
_URL = Field(
    default=None,
    max_length=2000,
    description="Where a participant who is done is sent; {code} in it is replaced by the completion code.",
    examples=["https://app.prolific.com/submissions/complete?cc={code}"],
)
StudyStatus = Literal["open", "closed"]


def _check_completion_url(url: str | None) -> str | None:
    from urllib.parse import urlsplit

    if url is None:
        return None
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc or any(ord(c) <= 0x20 for c in url):
        raise ValueError("must be an absolute http:// or https:// URL without spaces")
    return url


def check_completion(code: str | None, url: str | None) -> None:
    """A study must say how a participant proves they finished: a code, a URL, or both."""
    if code is None and url is None:
        raise ValueError(
            "give completion_code, completion_url or both: a participant needs a way to prove they finished"
        )
    if url is not None and "{code}" in url and code is None:
        raise ValueError("completion_url has {code} but there is no completion_code to put there")


class StudyCreate(BaseModel):
    instructions: str = _STUDY_TEXT
    consent: str = _STUDY_TEXT
    quota: int = Field(ge=1, le=100_000, description="Usable labels (left, right, equal) each participant gives.")
    completion_code: str | None = _CODE
    completion_url: str | None = _URL
    participant_param: str = Field(default="PROLIFIC_PID", pattern=_PARAM_NAME)
    study_param: str | None = Field(default="STUDY_ID", pattern=_PARAM_NAME)
    session_param: str | None = Field(default="SESSION_ID", pattern=_PARAM_NAME)

    @field_validator("completion_url")
    @classmethod
    def _url(cls, url: str | None) -> str | None:
        return _check_completion_url(url)

    @model_validator(mode="after")
    def _completion(self) -> StudyCreate:
        check_completion(self.completion_code, self.completion_url)
        return self


class StudyUpdate(BaseModel):
    status: StudyStatus | None = None
    instructions: str | None = Field(default=None, max_length=20_000, pattern=_NO_NUL)
    consent: str | None = Field(default=None, max_length=20_000, pattern=_NO_NUL)
    quota: int | None = Field(default=None, ge=1, le=100_000)
    completion_code: str | None = _CODE
    completion_url: str | None = _URL

    @field_validator("completion_url")
    @classmethod
    def _url(cls, url: str | None) -> str | None:
        return _check_completion_url(url)


class StudyPublic(_Out):
    id: int
    experiment_id: int
    slug: str
    path: str = Field(description="The link to post on the platform, relative to the server: /s/<slug>.")
    instructions: str
    consent: str
    quota: int
    completion_code: str | None
    completion_url: str | None
    participant_param: str
    study_param: str | None
    session_param: str | None
    status: StudyStatus
    created_at: dt.datetime
    closed_at: dt.datetime | None
    participants: int = Field(description="Participants who opened the link.")
    consented: int = Field(description="Of them, those who consented.")
    completed: int = Field(description="Of them, those who gave their quota.")


class StudiesPublic(BaseModel):
    data: list[StudyPublic]
    count: int


class ParticipantPublic(_Out):
    id: int
    study_id: int
    labeller_id: int
    external_id: str
    external_study_id: str | None
    external_session_id: str | None
    created_at: dt.datetime
    consented_at: dt.datetime | None
    completed_at: dt.datetime | None
    usable_labels: int = Field(description="Their usable labels (left, right, equal) in the study's experiment.")


class ParticipantsPublic(BaseModel):
    data: list[ParticipantPublic]
    count: int
