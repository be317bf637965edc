"""Helpers shared by the API, assignment, export and CLI tests: seed a real database."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from app.auth import create_labeller
from app.db import Database
from app.models import Clip, Comparison, Experiment
from app.settings import Settings


@dataclass
class Seeded:
    experiment_id: int
    clip_ids: list[int]
    comparison_ids: list[int] = field(default_factory=list)


def database(url: str, **settings: object) -> Database:
    return Database(Settings(**settings), url=url)  # type: ignore[arg-type]


@contextmanager
def opened(url: str) -> Iterator[Database]:
    db = database(url)
    try:
        yield db
    finally:
        db.dispose()


def add_labeller(url: str, name: str, role: str = "labeller") -> tuple[int, str]:
    """(labeller id, token)."""
    with opened(url) as db, db.session() as s:
        labeller, token = create_labeller(s, name, role=role)
        return labeller.id, token


def seed(
    url: str,
    n_pairs: int,
    *,
    labels_wanted: int = 1,
    priorities: list[float] | None = None,
    name: str = "hopper",
    status: str = "active",
) -> Seeded:
    """An experiment with 2 clips per pair and ``n_pairs`` comparisons (ids in insert order)."""
    with opened(url) as db, db.session() as s:
        exp = Experiment(name=name, env_id="Hopper-v5", description="hop forward", status=status)
        s.add(exp)
        s.flush()
        clips = [
            Clip(experiment_id=exp.id, key=f"{name}-c{i}", video_path=f"clips/{name}/c{i}.mp4", n_steps=45, fps=30.0,
                 true_return=float(i))
            for i in range(2 * n_pairs)
        ]
        s.add_all(clips)
        s.flush()
        comps = [
            Comparison(experiment_id=exp.id, clip_a_id=clips[2 * i].id, clip_b_id=clips[2 * i + 1].id,
                       priority=(priorities[i] if priorities else 0.0), labels_wanted=labels_wanted)
            for i in range(n_pairs)
        ]
        s.add_all(comps)
        s.flush()
        return Seeded(exp.id, [c.id for c in clips], [c.id for c in comps])


def client(url: str, data_dir: Path, **settings: object):  # type: ignore[no-untyped-def]
    """An in-process TestClient on a migrated database (for the many small validation cases)."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    s = Settings(database_url=url, data_dir=data_dir, dev=True, secret="test-secret", **settings)  # type: ignore[arg-type]
    return TestClient(create_app(s, Database(s, url=url)))


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def experiment(c, h, n_pairs: int, config: dict | None = None, name: str = "hop") -> tuple[int, list[dict]]:
    """An experiment with ``n_pairs`` pairs of fresh clips, made through the admin API
    (client ``c``, admin headers ``h``); returns its id and the pairs as the API gave them."""
    exp = c.post("/api/v1/experiments", json={"name": name, "env_id": "Hopper-v5", "config": config or {}}, headers=h)
    exp = exp.json()["id"]
    clips = [{"key": f"{name}{i}", "video_path": f"clips/{name}{i}.mp4", "n_steps": 45, "fps": 30, "true_return": float(i)}
             for i in range(2 * n_pairs)]
    ids = [d["id"] for d in c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": clips}, headers=h).json()["data"]]
    pairs = [{"clip_a_id": ids[2 * i], "clip_b_id": ids[2 * i + 1]} for i in range(n_pairs)]
    return exp, c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": pairs}, headers=h).json()["data"]
