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
        assert s.execute(text("PRAGMA synchronous")).scalar() == 1  # NORMAL, the default
    db.dispose()
    db = Database(Settings(sqlite_synchronous="FULL"), url=sqlite_url)
    with db.session() as s:
        assert s.execute(text("PRAGMA synchronous")).scalar() == 2
    db.dispose()


def test_a_new_sqlite_database_and_its_journal_are_readable_by_their_owner_only(tmp_path):
    import stat

    from app.db import Database, upgrade
    from app.settings import Settings

    url = f"sqlite:///{tmp_path / 'fresh' / 'preflab.db'}"
    upgrade(url)
    db = Database(Settings(), url=url)
    with db.session() as s:
        s.execute(text("CREATE TABLE probe (x INTEGER)"))
        files = sorted((tmp_path / "fresh").iterdir())
        assert [f.name for f in files] == ["preflab.db", "preflab.db-shm", "preflab.db-wal"]
        assert {f.name: stat.S_IMODE(f.stat().st_mode) for f in files} == dict.fromkeys((f.name for f in files), 0o600)
    db.dispose()
