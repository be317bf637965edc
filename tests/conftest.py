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


# --- a real uvicorn server over HTTP -------------------------------------------------

import subprocess
from dataclasses import dataclass
from pathlib import Path

from preflab.serverproc import free_port  # noqa: F401  (the tests' free port, re-exported)


@dataclass
class LiveServer:
    url: str  # http://127.0.0.1:PORT
    database_url: str
    data_dir: Path
    process: subprocess.Popen
    log_path: Path

    def env(self) -> dict[str, str]:
        return server_env(self.database_url, self.data_dir)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def server_env(database_url: str, data_dir: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        PREFLAB_DATABASE_URL=database_url,
        PREFLAB_DATA_DIR=str(data_dir),
        PREFLAB_DEV="1",
        PREFLAB_SECRET="test-secret-not-for-production",
    )
    env.update(extra)
    return env


def start_server(database_url: str, data_dir: Path, log_path: Path, *, workers: int = 1, **extra: str) -> LiveServer:
    """Migrate the database, start uvicorn in a subprocess, wait until it answers."""
    from app.db import upgrade
    from preflab.serverproc import start_uvicorn

    upgrade(database_url)
    data_dir.mkdir(parents=True, exist_ok=True)
    proc, url = start_uvicorn(server_env(database_url, data_dir, **extra), log_path, workers=workers)
    return LiveServer(url, database_url, data_dir, proc, log_path)


@pytest.fixture
def live_server(db_url, tmp_path) -> Iterator[LiveServer]:
    """A real uvicorn serving preflab on a migrated database (SQLite and PostgreSQL)."""
    server = start_server(db_url, tmp_path / "data", tmp_path / "uvicorn.log")
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def sqlite_live_server(sqlite_url, tmp_path) -> Iterator[LiveServer]:
    """A real uvicorn on a SQLite file only (for browser tests)."""
    server = start_server(sqlite_url, tmp_path / "data", tmp_path / "uvicorn.log")
    try:
        yield server
    finally:
        server.stop()


def make_admin(database_url: str, name: str = "admin") -> str:
    """Create an admin directly in the database; returns its bearer token."""
    from app.auth import create_labeller
    from app.db import Database
    from app.settings import Settings

    db = Database(Settings(), url=database_url)
    with db.session() as s:
        _, token = create_labeller(s, name, role="admin")
    db.dispose()
    return token


# --- tiny demonstrations for end-to-end runs ------------------------------------------

@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory) -> Path:
    """Two short Hopper episodes of a fixed, hand-written gait (enough to exercise BC)."""
    import gymnasium as gym
    import numpy as np

    from trainer.types import Demos

    env = gym.make("Hopper-v5")
    obs_l, act_l, rew_l, term_l, ends = [], [], [], [], []
    for ep in range(2):
        obs, _ = env.reset(seed=ep)
        for t in range(120):
            action = np.clip(np.sin(0.2 * t + np.arange(3)), -1, 1).astype(np.float32)
            nxt, r, term, trunc, _ = env.step(action)
            obs_l.append(obs), act_l.append(action), rew_l.append(r), term_l.append(term)
            obs = nxt
            if term or trunc:
                break
        ends.append(len(obs_l))
    env.close()
    demos = Demos(
        obs=np.array(obs_l, dtype=np.float32),
        actions=np.array(act_l, dtype=np.float32),
        rewards=np.array(rew_l, dtype=np.float32),
        terminals=np.array(term_l),
        episode_ends=np.array(ends),
        meta={"env_id": "Hopper-v5", "source": "test gait"},
    )
    return demos.save(tmp_path_factory.mktemp("demos") / "demos.npz")


