"""Engine and session factory: one code path for SQLite (WAL, busy timeout) and PostgreSQL."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from app.settings import Settings, get_settings

if TYPE_CHECKING:
    from alembic.config import Config

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"


def sqlite_file(url: str) -> Path | None:
    """The file a SQLite URL names (None: in memory, a URI SQLite opens itself, not a URL)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        path = make_url(url).database
    except ArgumentError:  # not a URL: create_engine says so
        return None
    if not path or path == ":memory:" or path.startswith("file:"):
        return None
    return Path(path)


def private_sqlite_file(url: str) -> Path | None:
    """The SQLite file of ``url``, created readable by its owner only if it does not exist
    (labels and token hashes are in it); SQLite gives its -wal and -shm files the same mode.
    ``upgrade`` calls it: every preflab database is made by a migration."""
    file = sqlite_file(url)
    if file is None:
        return None
    file.parent.mkdir(parents=True, exist_ok=True)
    with suppress(FileExistsError):
        os.close(os.open(file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    return file


def make_engine(settings: Settings | None = None, url: str | None = None, *, immediate: bool = True) -> Engine:
    """An engine for ``url``; on SQLite, ``immediate`` makes every transaction take the write lock."""
    settings = settings or get_settings()
    url = url or settings.resolved_database_url
    if url.startswith("sqlite"):
        if (file := sqlite_file(url)) is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": settings.sqlite_busy_timeout_ms / 1000},
        )
        busy_ms, synchronous = settings.sqlite_busy_timeout_ms, settings.sqlite_synchronous

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            # pysqlite's own transaction handling defers BEGIN until the first write, which
            # lets two readers race to upgrade; we issue BEGIN ourselves (see below).
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={busy_ms}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA synchronous={synchronous}")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn: Connection) -> None:
            # IMMEDIATE takes the write lock at the start of every transaction: writers queue
            # on the busy timeout instead of failing with "database is locked" mid-transaction.
            # Read-only work (exports, dashboards) uses a second engine with a plain BEGIN so a
            # long export never holds the write lock.
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


class Database:
    """Holds the engine and a session factory; one per process (server, worker, CLI)."""

    def __init__(self, settings: Settings | None = None, url: str | None = None) -> None:
        self.settings = settings or get_settings()
        self.url = url or self.settings.resolved_database_url
        self.engine = make_engine(self.settings, self.url)
        self.sessionmaker = sessionmaker(self.engine, expire_on_commit=False)
        if self.url.startswith("sqlite"):
            self.read_engine = make_engine(self.settings, self.url, immediate=False)
        else:
            self.read_engine = self.engine
        self.read_sessionmaker = sessionmaker(self.read_engine, expire_on_commit=False)
        self._write_lock = threading.Lock() if self.is_sqlite else None

    @property
    def is_sqlite(self) -> bool:
        return self.url.startswith("sqlite")

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that commits on success and rolls back on error.

        On SQLite, writers in this process queue on a Python lock first: SQLite allows one
        writer, and its busy handler retries by sleeping (up to 100 ms a try), which under
        many threads turns a 1 ms wait into a 100 ms one. Other processes still queue on
        the busy timeout.
        """
        lock = self._write_lock
        # A plain Lock, not an RLock: FastAPI may enter and leave a yield-dependency in
        # different threads. The timeout mirrors SQLite's busy timeout.
        if lock is not None and not lock.acquire(timeout=self.settings.sqlite_busy_timeout_ms / 1000):
            raise TimeoutError("database is locked: another write transaction in this process did not finish in time")
        try:
            with self.sessionmaker() as session:
                try:
                    yield session
                    session.commit()
                except BaseException:
                    session.rollback()
                    raise
        finally:
            if lock is not None:
                lock.release()

    @contextmanager
    def read_session(self) -> Iterator[Session]:
        """A session for reads only: on SQLite it does not take the write lock."""
        # Closing (not rolling back) ends the transaction without expiring loaded objects,
        # so callers may read them after the block.
        with self.read_sessionmaker() as session:
            yield session

    def dispose(self) -> None:
        self.engine.dispose()
        if self.read_engine is not self.engine:
            self.read_engine.dispose()


def alembic_config(url: str) -> Config:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    """Apply migrations up to ``revision`` (what ``preflab db upgrade`` runs)."""
    from alembic import command

    if url.startswith("sqlite"):
        private_sqlite_file(url)
    command.upgrade(alembic_config(url), revision)
