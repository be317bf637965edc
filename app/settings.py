"""All of preflab's settings, in one place (environment variables with the PREFLAB_ prefix)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PLACEHOLDER_SECRET = "change-me-preflab-dev-secret"


class InsecureSettingsError(RuntimeError):
    """Raised when the server would run outside dev mode with the placeholder secret."""


class Settings(BaseSettings):
    """Read from ``PREFLAB_*`` environment variables (and a ``.env`` file if present)."""

    model_config = SettingsConfigDict(env_prefix="PREFLAB_", env_file=".env", extra="ignore")

    data_dir: Path = Field(
        default=Path("preflab-data"),
        description="Where the SQLite database, clips, segments and checkpoints live.",
    )
    cache_dir: Path | None = Field(
        default=None,
        description="Where preflab keeps what it makes at first use (Humanoid-v5's default demos); "
        "default $XDG_CACHE_HOME/preflab, else ~/.cache/preflab.",
    )
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL; default sqlite:///<data_dir>/preflab.db. "
        "Use postgresql+psycopg://user@host/db to scale out.",
    )
    host: str = Field(default="127.0.0.1", description="Address the server listens on.")
    port: int = Field(default=8000, description="Port the server listens on.")
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        allow_inf_nan=False,
        description="A request's line and headers must arrive within this many seconds (slow clients are closed).",
    )
    body_timeout_s: float = Field(
        default=20.0, gt=0, allow_inf_nan=False, description="A request body may pause at most this many seconds."
    )
    keep_alive_s: float = Field(
        default=5.0,
        gt=0,
        allow_inf_nan=False,
        description="An idle kept-alive connection closes after this many seconds; behind a reverse proxy "
        "that reuses connections, make it longer than the proxy's own idle timeout.",
    )
    secret: str = Field(
        default=PLACEHOLDER_SECRET,
        description="Keys the hash under which browser session ids are stored (changing it signs every "
        "browser out). Must be set outside dev mode.",
    )
    dev: bool = Field(default=False, description="Development mode: allows the placeholder secret.")
    lease_seconds: int = Field(
        default=600, ge=5, description="How long a labeller holds an assigned pair before it returns to the pool."
    )
    sqlite_busy_timeout_ms: int = Field(default=15000, ge=0, description="SQLite busy timeout.")
    sqlite_synchronous: Literal["NORMAL", "FULL"] = Field(
        default="NORMAL",
        description="SQLite's durability (WAL mode). NORMAL: a crash or kill of any preflab process loses "
        "nothing; a power cut or OS crash can lose the last commits (never corrupts). FULL: those too "
        "survive, each commit waits for the disk.",
    )
    max_body_bytes: int = Field(default=1_000_000, description="Largest request body the API accepts.")
    session_idle_seconds: int = Field(
        default=12 * 3600, ge=1, description="A browser session unused for this long is signed out."
    )
    session_max_seconds: int = Field(
        default=7 * 24 * 3600, ge=1, description="A browser session ends this long after sign-in, however used."
    )
    token_ttl_days: float = Field(
        default=30,
        ge=0,
        allow_inf_nan=False,
        description="A token (and so its /t/<token> sign-in link) stops working this many days after it "
        "was issued; rotating issues a new one. 0: tokens never expire.",
    )
    cookie_secure: bool | None = Field(
        default=None,
        description="Mark cookies Secure (sent over HTTPS only). Default: on, except with PREFLAB_DEV=1. "
        "Plain-HTTP requests to a loopback address (localhost, 127.0.0.1) get no Secure flag either way.",
    )

    study_joins_per_minute_per_ip: int = Field(
        default=10,
        ge=1,
        description="At most this many new participants a minute from one client address through study links "
        "(/s/<slug>); more get 429. Counted per server process.",
    )
    study_joins_per_minute_per_study: int = Field(
        default=120,
        ge=1,
        description="At most this many new participants a minute in one study, from all addresses together; "
        "more get 429. Counted per server process.",
    )

    @model_validator(mode="after")
    def _resolve(self) -> Settings:
        self.data_dir = Path(self.data_dir).expanduser()
        return self

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'preflab.db').resolve()}"

    @property
    def secure_cookies(self) -> bool:
        """``cookie_secure`` resolved: on unless set off, or left unset in dev mode."""
        return (not self.dev) if self.cookie_secure is None else self.cookie_secure

    @property
    def is_sqlite(self) -> bool:
        return self.resolved_database_url.startswith("sqlite")

    def check_secret(self) -> None:
        """Refuse the placeholder secret unless in dev mode (call before serving)."""
        if self.secret == PLACEHOLDER_SECRET and not self.dev:
            raise InsecureSettingsError(
                "PREFLAB_SECRET is the placeholder value. Set PREFLAB_SECRET to a long random "
                "string (e.g. `python -c 'import secrets; print(secrets.token_urlsafe(32))'`), "
                "or set PREFLAB_DEV=1 for local development."
            )


@lru_cache
def get_settings() -> Settings:
    return Settings()
