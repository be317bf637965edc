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


def test_0005_unmarks_gold_pairs_without_an_answer_and_then_requires_one(db_url):
    """A pair marked gold before 0005 had no known answer: it can measure nothing, so the
    upgrade makes it ordinary; afterwards a gold pair without an answer is refused."""
    import pytest
    from sqlalchemy.exc import IntegrityError

    from app.db import upgrade

    upgrade(db_url, "0004")
    engine = create_engine(db_url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiment (name, env_id, description, config, status, created_at) "
                          "VALUES ('e', 'Hopper-v5', '', '{}', 'active', '2026-12-20 00:00:00')"))
        for key in ("a", "b"):
            conn.execute(text("INSERT INTO clip (experiment_id, key, video_path, n_steps, fps, info, created_at) "
                              f"VALUES (1, '{key}', 'clips/{key}.mp4', 45, 30, '{{}}', '2026-12-20 00:00:00')"))
        conn.execute(text("INSERT INTO comparison (experiment_id, clip_a_id, clip_b_id, priority, labels_wanted, "
                          "labels_done, needs_labels, is_gold, created_at) "
                          "VALUES (1, 1, 2, 0, 1, 0, true, true, '2026-12-20 00:00:00')"))
    upgrade(db_url)
    with engine.begin() as conn:
        assert conn.execute(text("SELECT is_gold, gold_answer FROM comparison")).one() == (False, None)
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("UPDATE comparison SET is_gold = true"))
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("UPDATE comparison SET gold_answer = 'clip_c', is_gold = true"))
    with engine.begin() as conn:
        conn.execute(text("UPDATE comparison SET gold_answer = 'clip_b', is_gold = true"))
        assert conn.execute(text("SELECT is_gold, gold_answer FROM comparison")).one() == (True, "clip_b")
    engine.dispose()


def test_0007_adds_label_strength_null_for_old_labels_only_on_left_right_and_keeps_ids_unique(db_url):
    """Labels stored before 0007 have no strength; afterwards only a left/right label may
    have one, much or slightly; and on SQLite the label ids still never come back (the
    column is added in place, the table's AUTOINCREMENT kept)."""
    import pytest
    from sqlalchemy.exc import IntegrityError

    from app.db import upgrade

    upgrade(db_url, "0006_studies")
    engine = create_engine(db_url)
    now = "'2026-12-20 00:00:00'"
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiment (name, env_id, description, config, status, created_at) "
                          f"VALUES ('e', 'Hopper-v5', '', '{{}}', 'active', {now})"))
        conn.execute(text("INSERT INTO labeller (name, role, token_hash, token_issued_at, active, created_at) "
                          f"VALUES ('ann', 'labeller', 'h', {now}, true, {now})"))
        for key in ("a", "b", "c", "d"):
            conn.execute(text("INSERT INTO clip (experiment_id, key, video_path, n_steps, fps, info, created_at) "
                              f"VALUES (1, '{key}', 'clips/{key}.mp4', 45, 30, '{{}}', {now})"))
        for a, b in ((1, 2), (3, 4)):
            conn.execute(text("INSERT INTO comparison (experiment_id, clip_a_id, clip_b_id, priority, labels_wanted, "
                              f"labels_done, needs_labels, is_gold, created_at) VALUES (1, {a}, {b}, 0, 1, 1, false, false, {now})"))
        for comparison, choice in ((1, "left"), (2, "equal")):
            conn.execute(text("INSERT INTO label (experiment_id, comparison_id, labeller_id, left_clip_id, right_clip_id, "
                              f"choice, created_at, updated_at) VALUES (1, {comparison}, 1, 1, 2, '{choice}', {now}, {now})"))
        conn.execute(text("DELETE FROM label WHERE id = 2"))  # undone: its id must not come back
    upgrade(db_url)
    with engine.begin() as conn:
        assert conn.execute(text("SELECT id, choice, strength FROM label")).all() == [(1, "left", None)]
        conn.execute(text("INSERT INTO label (experiment_id, comparison_id, labeller_id, left_clip_id, right_clip_id, "
                          f"choice, created_at, updated_at) VALUES (1, 2, 1, 3, 4, 'equal', {now}, {now})"))
        assert conn.execute(text("SELECT max(id) FROM label")).scalar() == 3
    for bad in ("UPDATE label SET strength = 'much' WHERE choice = 'equal'",
                "UPDATE label SET strength = 'very' WHERE choice = 'left'"):
        with pytest.raises(IntegrityError), engine.begin() as conn:
            conn.execute(text(bad))
    with engine.begin() as conn:
        conn.execute(text("UPDATE label SET strength = 'slightly' WHERE choice = 'left'"))
        assert conn.execute(text("SELECT choice, strength FROM label ORDER BY id")).all() == [
            ("left", "slightly"), ("equal", None)]
    engine.dispose()
    from alembic import command

    from app.db import alembic_config

    command.downgrade(alembic_config(db_url), "0006_studies")  # and back: the column goes, the labels stay
    engine = create_engine(db_url)
    with engine.begin() as conn:
        assert conn.execute(text("SELECT id, choice FROM label ORDER BY id")).all() == [(1, "left"), (3, "equal")]
    engine.dispose()
