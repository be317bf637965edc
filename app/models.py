"""The schema, in one place. Alembic migrations in ``migrations/`` are generated from it.

Preferences are always stored against clip ids (``left_clip_id``/``right_clip_id`` as
displayed, plus the choice), never only as "left"/"right".
"""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    TypeDecorator,
    UniqueConstraint,
    delete,
    event,
    inspect,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

from app.contract import choices

# The choices a labeller can make, and what each means for training: app/contract/choices.py.
CHOICES = choices.CHOICES
# How much better, where the experiment asks (only on left/right answers; null: not said).
STRENGTHS = choices.STRENGTHS
ROLES = ("admin", "labeller")
# A gold pair's known answer, against the comparison's own clips (never the sides shown).
GOLD_ANSWERS = ("clip_a", "clip_b", "equal")
EXPERIMENT_STATUSES = ("active", "paused", "done")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite has no timezone type)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use timezone-aware UTC")
        value = value.astimezone(dt.UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict[Any, Any]] = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON}

    if TYPE_CHECKING:
        # Every model here maps one Table; SQLAlchemy types ``__table__`` as the wider FromClause
        # (a class may be mapped onto a join), which core insert()/update() on it do not accept.
        __table__: ClassVar[Table]


class Experiment(Base):
    __tablename__ = "experiment"
    __table_args__ = (CheckConstraint(f"status IN {EXPERIMENT_STATUSES}", name="status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    env_id: Mapped[str] = mapped_column(String(100))
    description: Mapped[str] = mapped_column(Text, default="")
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default="active")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    @property
    def preference_strength(self) -> bool:
        """Whether its labellers say how much better (its resolved ``preference_strength`` setting)."""
        from app.experiment_config import experiment_settings

        return experiment_settings(self).preference_strength


class Labeller(Base):
    __tablename__ = "labeller"
    __table_args__ = (CheckConstraint(f"role IN {ROLES}", name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(20), default="labeller")
    # sha256 of the token; tokens are random and long, so no slow hash is needed.
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    # When the current token was issued; it expires PREFLAB_TOKEN_TTL_DAYS later (app.auth).
    token_issued_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    @property
    def token_expires_at(self) -> dt.datetime | None:
        """When the current token (and its sign-in link) stops working; None: never."""
        from app.auth import token_expires_at

        return token_expires_at(self.token_issued_at)


class BrowserSession(Base):
    """A signed-in browser (app/websession.py). The cookie holds a random id; this row holds
    only a keyed hash of it, so the database never contains a working cookie."""

    __tablename__ = "browser_session"

    id: Mapped[int] = mapped_column(primary_key=True)
    id_hash: Mapped[str] = mapped_column(String(64), unique=True)
    labeller_id: Mapped[int] = mapped_column(ForeignKey("labeller.id", ondelete="CASCADE"), index=True)
    # What the session's forms post back and its API calls send as X-CSRF-Token.
    csrf: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # Updated at most once a minute (app/websession.py); idle expiry counts from it.
    last_seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # The absolute end, fixed at sign-in.
    expires_at: Mapped[dt.datetime] = mapped_column()


@event.listens_for(Session, "before_flush")
def _end_browser_sessions_of_changed_credentials(session: Session, _context: Any, _instances: Any) -> None:
    """A labeller whose token is replaced or who is deactivated is signed out of every browser.

    Enforced here, at the ORM, so that every path (API, CLI, scripts) that rotates a token
    or sets ``active = False`` ends the sessions in the same transaction.
    """
    ended = [
        labeller.id
        for labeller in session.dirty
        if isinstance(labeller, Labeller)
        and labeller.id is not None
        and (
            inspect(labeller).attrs.token_hash.history.has_changes()
            or (inspect(labeller).attrs.active.history.has_changes() and not labeller.active)
        )
    ]
    if ended:
        session.execute(delete(BrowserSession).where(BrowserSession.labeller_id.in_(ended)))


class Round(Base):
    """One trainer round of an experiment: the policy checkpoint its clips came from."""

    __tablename__ = "round"
    __table_args__ = (UniqueConstraint("experiment_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    checkpoint_path: Mapped[str | None] = mapped_column(String(500), default=None)
    status: Mapped[str] = mapped_column(String(20), default="running")
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(default=None)


class Clip(Base):
    __tablename__ = "clip"
    __table_args__ = (UniqueConstraint("experiment_id", "key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"), index=True)
    round_id: Mapped[int | None] = mapped_column(ForeignKey("round.id", ondelete="SET NULL"), default=None)
    # Idempotency key chosen by the producer (e.g. "r3-e2-s1"): re-inserting after a crash
    # finds the existing clip instead of duplicating it.
    key: Mapped[str] = mapped_column(String(200))
    video_path: Mapped[str] = mapped_column(String(500), index=True)  # relative to the data dir
    segment_path: Mapped[str | None] = mapped_column(String(500), default=None)
    n_steps: Mapped[int] = mapped_column(Integer)
    fps: Mapped[float] = mapped_column(Float)
    # Never shown to labellers; used by synthetic teachers and evaluation.
    true_return: Mapped[float | None] = mapped_column(Float, default=None)
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    round: Mapped[Round | None] = relationship()


class Comparison(Base):
    __tablename__ = "comparison"
    __table_args__ = (
        UniqueConstraint("experiment_id", "clip_a_id", "clip_b_id"),
        CheckConstraint("clip_a_id <> clip_b_id", name="distinct_clips"),
        CheckConstraint("labels_wanted >= 1", name="labels_wanted"),
        CheckConstraint(f"gold_answer IS NULL OR gold_answer IN {GOLD_ANSWERS}", name="gold_answer"),
        # A gold pair has its known answer, and only a gold pair has one.
        CheckConstraint(
            "(is_gold AND gold_answer IS NOT NULL) OR (NOT is_gold AND gold_answer IS NULL)", name="gold_known"
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"))
    clip_a_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    clip_b_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    round_id: Mapped[int | None] = mapped_column(ForeignKey("round.id", ondelete="SET NULL"), default=None)
    priority: Mapped[float] = mapped_column(Float, default=0.0)
    labels_wanted: Mapped[int] = mapped_column(Integer, default=1)
    # Labels received (any choice but skip: a skip frees the slot for someone else);
    # kept by app/labelling.py so the assignment query need not count rows.
    labels_done: Mapped[int] = mapped_column(Integer, default=0)
    # labels_done < labels_wanted, kept by app/labelling.py: the queue index leads with it so
    # that finding the next pair never walks the (ever-growing) finished pairs.
    needs_labels: Mapped[bool] = mapped_column(Boolean, default=True)
    # A gold pair (app/gold.py) is mixed into every labeller's queue, once each, and its
    # known answer measures labellers (app/quality.py); it stays needs_labels forever.
    is_gold: Mapped[bool] = mapped_column(Boolean, default=False)
    gold_answer: Mapped[str | None] = mapped_column(String(10), default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    clip_a: Mapped[Clip] = relationship(foreign_keys=[clip_a_id])
    clip_b: Mapped[Clip] = relationship(foreign_keys=[clip_b_id])


# The queue order (app/assignment.py): highest priority first, ties oldest first.
Index(
    "ix_comparison_queue",
    Comparison.experiment_id,
    Comparison.needs_labels,
    Comparison.priority.desc(),
    Comparison.id,
)


class Assignment(Base):
    """A lease: this labeller is shown this pair, with this clip on the left, until expires_at."""

    __tablename__ = "assignment"
    __table_args__ = (
        UniqueConstraint("comparison_id", "labeller_id"),
        Index("ix_assignment_labeller_open", "labeller_id", "experiment_id", "expires_at"),
        Index("ix_assignment_live", "experiment_id", "expires_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"))
    comparison_id: Mapped[int] = mapped_column(ForeignKey("comparison.id", ondelete="CASCADE"))
    labeller_id: Mapped[int] = mapped_column(ForeignKey("labeller.id", ondelete="CASCADE"))
    left_clip_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    right_clip_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # The lease is live while expires_at > now and completed_at is NULL. Answering sets
    # expires_at to the answer time too, so "live" is a range scan on expires_at alone.
    expires_at: Mapped[dt.datetime] = mapped_column()
    completed_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    # Set when the labeller undoes their answer: reopened pairs go first in their queue.
    reopened_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    comparison: Mapped[Comparison] = relationship()


class Label(Base):
    __tablename__ = "label"
    __table_args__ = (
        UniqueConstraint("comparison_id", "labeller_id"),
        CheckConstraint(f"choice IN {CHOICES}", name="choice"),
        CheckConstraint(
            f"strength IS NULL OR (strength IN {STRENGTHS} AND choice IN {choices.STRENGTH_CHOICES})", name="strength"
        ),
        Index("ix_label_experiment_id", "experiment_id", "id"),
        Index("ix_label_labeller", "labeller_id", "experiment_id", "created_at"),
        # Never reuse the id of an undone label: exports page with since_id.
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"))
    comparison_id: Mapped[int] = mapped_column(ForeignKey("comparison.id", ondelete="CASCADE"))
    labeller_id: Mapped[int] = mapped_column(ForeignKey("labeller.id", ondelete="CASCADE"))
    left_clip_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    right_clip_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    choice: Mapped[str] = mapped_column(String(20))
    # "much" or "slightly" better, on a left/right answer where the experiment asks
    # (its preference_strength setting); null otherwise (app/contract/choices.py).
    strength: Mapped[str | None] = mapped_column(String(10), default=None)
    response_ms: Mapped[int | None] = mapped_column(Integer, default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)  # when the server stored it
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # When the labeller answered, by their browser's clock (null if the client did not say):
    # later than created_at only by clock skew; earlier by the time an answer waited offline.
    answered_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    @property
    def chosen_clip_id(self) -> int | None:
        if self.choice == "left":
            return self.left_clip_id
        if self.choice == "right":
            return self.right_clip_id
        return None


class Metric(Base):
    __tablename__ = "metric"
    __table_args__ = (Index("ix_metric_experiment_name", "experiment_id", "name", "round_index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"))
    round_index: Mapped[int | None] = mapped_column(Integer, default=None)
    step: Mapped[int | None] = mapped_column(Integer, default=None)
    name: Mapped[str] = mapped_column(String(100))
    value: Mapped[float] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WorkerState(Base):
    """The trainer worker's lock, heartbeat and phase for one experiment."""

    __tablename__ = "worker_state"

    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"), primary_key=True)
    worker_id: Mapped[str | None] = mapped_column(String(100), default=None)
    lease_until: Mapped[dt.datetime | None] = mapped_column(default=None)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    phase: Mapped[str] = mapped_column(String(200), default="idle")
    progress: Mapped[float | None] = mapped_column(Float, default=None)
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)


STUDY_STATUSES = ("open", "closed")


class Study(Base):
    """A link an operator posts on a study platform (``/s/<slug>``, app/studies/): whoever
    opens it with a participant id gets a labeller of their own in one experiment, and a
    completion code once they have given ``quota`` usable labels."""

    __tablename__ = "study"
    __table_args__ = (
        CheckConstraint(f"status IN {STUDY_STATUSES}", name="status"),
        CheckConstraint("quota >= 1", name="quota"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiment.id", ondelete="CASCADE"), index=True)
    # Random (secrets.token_urlsafe): the link is the only way in, so it must not be guessable.
    slug: Mapped[str] = mapped_column(String(64), unique=True)
    instructions: Mapped[str] = mapped_column(Text, default="")
    consent: Mapped[str] = mapped_column(Text, default="")
    quota: Mapped[int] = mapped_column(Integer)  # usable labels (left/right/equal) per participant
    completion_code: Mapped[str | None] = mapped_column(String(100), default=None)
    completion_url: Mapped[str | None] = mapped_column(String(2000), default=None)
    # The link's query parameters the platform fills in (Prolific's by default: the defaults
    # live in app.api.schemas.StudyCreate; a column default would turn an explicit None back
    # into the default name).
    participant_param: Mapped[str] = mapped_column(String(64))
    study_param: Mapped[str | None] = mapped_column(String(64))
    session_param: Mapped[str | None] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(20), default="open")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[dt.datetime | None] = mapped_column(default=None)


class Participant(Base):
    """Someone who came through a study link: their platform id and their own labeller."""

    __tablename__ = "participant"
    __table_args__ = (UniqueConstraint("study_id", "external_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"))
    # One labeller per participant: the quota hook (app/studies/quota.py) finds the
    # participant by it on every queue request.
    labeller_id: Mapped[int] = mapped_column(ForeignKey("labeller.id", ondelete="CASCADE"), unique=True)
    external_id: Mapped[str] = mapped_column(String(64))  # e.g. PROLIFIC_PID
    external_study_id: Mapped[str | None] = mapped_column(String(64), default=None)
    external_session_id: Mapped[str | None] = mapped_column(String(64), default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    consented_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    # When the server first found the quota met (the page asks right after the last answer).
    completed_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    study: Mapped[Study] = relationship()
