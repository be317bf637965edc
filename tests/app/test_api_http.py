"""The API over real HTTP: a uvicorn subprocess on SQLite and on PostgreSQL, httpx clients."""

from __future__ import annotations

import json
import threading
from collections import Counter

import httpx
from sqlalchemy import select

from app.models import Comparison, Label
from tests.app.api_support import bearer, opened
from tests.conftest import make_admin


def setup_experiment(base: str, admin: dict, n_pairs: int, n_labellers: int) -> tuple[int, list[str]]:
    """What an operator (or the trainer) does: experiment, clips, pairs, labellers, all over the API."""
    with httpx.Client(base_url=base, headers=admin, timeout=30) as c:
        exp = c.post("/api/v1/experiments", json={"name": "hop", "env_id": "Hopper-v5", "description": "Hop."}).json()["id"]
        clips = [{"key": f"c{i}", "video_path": f"clips/c{i}.mp4", "n_steps": 45, "fps": 30} for i in range(2 * n_pairs)]
        ids = [d["id"] for d in c.post(f"/api/v1/experiments/{exp}/clips", json={"clips": clips}).raise_for_status().json()["data"]]
        pairs = [{"clip_a_id": ids[2 * i], "clip_b_id": ids[2 * i + 1], "priority": float(i % 3)} for i in range(n_pairs)]
        c.post(f"/api/v1/experiments/{exp}/comparisons", json={"comparisons": pairs}).raise_for_status()
        tokens = [c.post("/api/v1/labellers", json={"name": f"l{i}"}).raise_for_status().json()["token"] for i in range(n_labellers)]
    return exp, tokens


def test_label_undo_change_and_export_over_http(live_server):
    admin = bearer(make_admin(live_server.database_url))
    exp, (token,) = setup_experiment(live_server.url, admin, 3, 1)
    with httpx.Client(base_url=live_server.url, headers=bearer(token), timeout=30) as c:
        a = c.get(f"/api/v1/experiments/{exp}/next").json()["assignment"]
        r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left", "response_ms": 800})
        assert r.status_code == 201
        label = r.json()
        assert c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}).status_code == 200
        assert c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "right"}).status_code == 409
        r = c.post("/api/v1/labels", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422
        undone = c.delete(f"/api/v1/labels/{label['id']}").json()
        assert undone["assignment"]["assignment_id"] == a["assignment_id"]
        again = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "skip"}).json()
        changed = c.put(f"/api/v1/labels/{again['id']}", json={"choice": "right"}).json()
        assert changed["chosen_clip_id"] == a["right"]["clip_id"]
        progress = c.get(f"/api/v1/experiments/{exp}/progress").json()
        assert progress == {"labelled_today": 1, "labelled_total": 1, "queue_remaining": 2, "quota_remaining": None}
        assert c.get("/api/v1/labels/export").status_code == 403
    with httpx.Client(base_url=live_server.url, headers=admin, timeout=30) as c:
        with c.stream("GET", "/api/v1/labels/export", params={"format": "jsonl", "experiment_id": exp}) as r:
            assert r.status_code == 200 and r.headers["content-type"] == "application/x-ndjson"
            lines = [json.loads(line) for line in r.iter_lines() if line]
    assert [(x["label_id"], x["choice"], x["labeller"]) for x in lines] == [(again["id"], "right", "l0")]


def test_body_limit_over_http_with_and_without_content_length(live_server):
    token = make_admin(live_server.database_url)
    with httpx.Client(base_url=live_server.url, headers=bearer(token), timeout=30) as c:
        r = c.post("/api/v1/experiments", content=b"x" * 1_200_000, headers={"content-type": "application/json"})
        assert r.status_code == 413 and "smaller" in r.json()["detail"]

        def chunks():
            for _ in range(30):
                yield b"y" * 50_000

        r = c.post("/api/v1/experiments", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413


def test_concurrent_http_labellers_never_share_a_single_label_pair(live_server):
    """12 labellers with their own connections ask at once; every pair is labelled exactly once."""
    n_pairs, n_labellers = 36, 12
    exp, tokens = setup_experiment(live_server.url, bearer(make_admin(live_server.database_url)), n_pairs, n_labellers)
    handed: list[tuple[int, str]] = []
    errors: list[BaseException] = []
    lock = threading.Lock()
    start = threading.Barrier(n_labellers)

    def work(token: str) -> None:
        try:
            with httpx.Client(base_url=live_server.url, headers=bearer(token), timeout=60) as c:
                start.wait()
                while True:
                    got = c.get(f"/api/v1/experiments/{exp}/queue", params={"n": 2}).raise_for_status().json()["assignments"]
                    if not got:
                        return
                    with lock:
                        handed.extend((a["comparison_id"], token) for a in got)
                    r = c.post("/api/v1/labels", json={"assignment_id": got[0]["assignment_id"], "choice": "left"})
                    assert r.status_code == 201, r.text
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in tokens]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert not errors, errors
    holders: dict[int, set[str]] = {}
    for cid, who in handed:
        holders.setdefault(cid, set()).add(who)
    assert all(len(h) == 1 for h in holders.values()), "a single-label pair went to two labellers"
    with opened(live_server.database_url) as db, db.read_session() as s:
        per_pair = Counter(s.scalars(select(Label.comparison_id)))
        done = {c.id: c.labels_done for c in s.scalars(select(Comparison))}
    assert len(per_pair) == n_pairs and set(per_pair.values()) == {1}
    assert set(done.values()) == {1}
