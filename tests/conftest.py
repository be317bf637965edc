"""Shared fixtures: real databases (a SQLite file and a fresh PostgreSQL database per test)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

PG_ADMIN_URL = os.environ.get("PREFLAB_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def _pg_available() -> bool:
    try:
        import psycopg

        with psycopg.connect(PG_ADMIN_URL.replace("+psycopg", ""), connect_timeout=3):
            return True
    except Exception:
        return False


@pytest.fixture(scope="session")
def pg_available() -> bool:
    return _pg_available()


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'preflab.db'}"


@pytest.fixture
def pg_url(pg_available) -> Iterator[str]:
    """A brand-new PostgreSQL database, dropped after the test."""
    if not pg_available:
        if os.environ.get("PREFLAB_REQUIRE_PG"):
            pytest.fail(f"PostgreSQL is required (PREFLAB_REQUIRE_PG is set) but {PG_ADMIN_URL} is unreachable")
        pytest.skip("PostgreSQL not reachable")
    import psycopg

    name = f"preflab_t_{uuid.uuid4().hex[:10]}"
    admin = PG_ADMIN_URL.replace("+psycopg", "")
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    base = PG_ADMIN_URL.rsplit("/", 1)[0]
    try:
        yield f"{base}/{name}"
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db_url(request) -> str:
    """Run the test once on a SQLite file and once on a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return request.getfixturevalue("sqlite_url")
    return request.getfixturevalue("pg_url")


@pytest.fixture
def migrated_url(db_url) -> str:
    """A database URL whose schema was created by ``alembic upgrade head``."""
    from app.db import upgrade

    upgrade(db_url)
    return db_url
