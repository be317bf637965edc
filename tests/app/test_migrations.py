"""The schema that migrations build is the schema the models describe."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, inspect, text

from app.models import Base


def test_upgrade_head_matches_models(migrated_url):
    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        diff = compare_metadata(ctx, Base.metadata)
    engine.dispose()
    assert diff == [], f"models and migrations disagree; run `preflab db revision -m ...`: {diff}"


def test_upgrade_creates_every_table_and_is_repeatable(migrated_url):
    from app.db import upgrade

    upgrade(migrated_url)  # a second upgrade is a no-op, not an error
    engine = create_engine(migrated_url)
    tables = set(inspect(engine).get_table_names())
    engine.dispose()
    assert set(Base.metadata.tables) <= tables


def test_sqlite_runs_in_wal_mode_with_busy_timeout(sqlite_url):
    from app.db import Database, upgrade
    from app.settings import Settings

    upgrade(sqlite_url)
    db = Database(Settings(sqlite_busy_timeout_ms=4321), url=sqlite_url)
    with db.session() as s:
        assert s.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert s.execute(text("PRAGMA busy_timeout")).scalar() == 4321
        assert s.execute(text("PRAGMA foreign_keys")).scalar() == 1
    db.dispose()
