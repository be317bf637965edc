"""Labeller endpoints: next/queue/progress, submit/change/undo, bad input and safety.

In-process TestClient on a real database (SQLite file and PostgreSQL); HTTP-level
behaviour over a real uvicorn is in test_api_http.py.
"""

from __future__ import annotations

import datetime as dt
import json
import re

import pytest
from sqlalchemy import select, update

from app.models import Assignment, Label, Labeller
from tests.app.api_support import add_labeller, bearer, client, opened, seed


@pytest.fixture
def world(migrated_url, tmp_path):
    seeded = seed(migrated_url, 3, priorities=[0.0, 2.0, 1.0])
    _, admin = add_labeller(migrated_url, "root", "admin")
    ann_id, ann = add_labeller(migrated_url, "ann")
    bob_id, bob = add_labeller(migrated_url, "bob")
    with client(migrated_url, tmp_path / "data") as c:
        yield dict(c=c, url=migrated_url, exp=seeded.experiment_id, pairs=seeded.comparison_ids,
                   admin=bearer(admin), ann=bearer(ann), bob=bearer(bob), ann_id=ann_id, bob_id=bob_id, ann_token=ann)


def stored_labels(url: str) -> list[tuple[int, str]]:
    with opened(url) as db, db.read_session() as s:
        return [(l.labeller_id, l.choice) for l in s.scalars(select(Label).order_by(Label.id))]


def test_next_shows_the_top_pair_with_clip_urls_and_progress(world):
    c = world["c"]
    r = c.get(f"/api/v1/experiments/{world['exp']}/next", headers=world["ann"])
    assert r.status_code == 200
    body = r.json()
    a = body["assignment"]
    assert a["comparison_id"] == world["pairs"][1]  # priority 2
    for side in ("left", "right"):
        assert a[side]["url"].startswith("/media/clips/hopper/") and a[side]["url"].endswith(".mp4")
        assert a[side]["duration_s"] == 1.5 and a[side]["n_steps"] == 45
    assert a["left"]["clip_id"] != a["right"]["clip_id"]
    assert body["progress"] == {"labelled_today": 0, "labelled_total": 0, "queue_remaining": 3, "quota_remaining": None}


def test_queue_prefetch_and_empty_queue(world):
    c, exp = world["c"], world["exp"]
    q = c.get(f"/api/v1/experiments/{exp}/queue?n=5", headers=world["ann"]).json()
    assert [a["comparison_id"] for a in q["assignments"]] == [world["pairs"][1], world["pairs"][2], world["pairs"][0]]
    # bob finds nothing: ann holds every (single-label) pair.
    assert c.get(f"/api/v1/experiments/{exp}/queue", headers=world["bob"]).json() == {
        "assignments": [], "progress": {"labelled_today": 0, "labelled_total": 0, "queue_remaining": 0, "quota_remaining": None}}
    assert c.get(f"/api/v1/experiments/{exp}/next", headers=world["bob"]).json()["assignment"] is None
    assert c.get(f"/api/v1/experiments/{exp}/queue?n=6", headers=world["ann"]).status_code == 422
    assert c.get(f"/api/v1/experiments/999/next", headers=world["ann"]).status_code == 404


def test_submit_repeat_conflict_change_undo(world):
    c, exp = world["c"], world["exp"]
    a = c.get(f"/api/v1/experiments/{exp}/next", headers=world["ann"]).json()["assignment"]
    body = {"assignment_id": a["assignment_id"], "choice": "right", "response_ms": 1234}
    r = c.post("/api/v1/labels", json=body, headers=world["ann"])
    assert r.status_code == 201, r.text
    label = r.json()
    assert label["chosen_clip_id"] == a["right"]["clip_id"]
    assert (label["left_clip_id"], label["right_clip_id"]) == (a["left"]["clip_id"], a["right"]["clip_id"])
    assert c.post("/api/v1/labels", json=body, headers=world["ann"]).status_code == 200  # idempotent
    r = c.post("/api/v1/labels", json={**body, "choice": "left"}, headers=world["ann"])
    assert r.status_code == 409 and f"PUT /api/v1/labels/{label['id']}" in r.json()["detail"]
    assert stored_labels(world["url"]) == [(world["ann_id"], "right")]
    progress = c.get(f"/api/v1/experiments/{exp}/progress", headers=world["ann"]).json()
    assert progress == {"labelled_today": 1, "labelled_total": 1, "queue_remaining": 2, "quota_remaining": None}

    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "equal"}, headers=world["ann"])
    assert r.status_code == 200 and r.json()["choice"] == "equal" and r.json()["chosen_clip_id"] is None
    assert r.json()["response_ms"] == 1234

    r = c.delete(f"/api/v1/labels/{label['id']}", headers=world["ann"])
    assert r.status_code == 200
    undone = r.json()
    assert undone["undone"] == label["id"]
    assert undone["assignment"]["assignment_id"] == a["assignment_id"]
    assert undone["assignment"]["left"] == a["left"] and undone["assignment"]["right"] == a["right"]
    assert stored_labels(world["url"]) == []
    again = c.get(f"/api/v1/experiments/{exp}/queue?n=2", headers=world["ann"]).json()["assignments"]
    assert again[0]["assignment_id"] == a["assignment_id"]


def test_mine_lists_only_own_labels_newest_first(world):
    c, exp = world["c"], world["exp"]
    for who in ("ann", "ann", "bob"):
        a = c.get(f"/api/v1/experiments/{exp}/next", headers=world[who]).json()["assignment"]
        assert c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}, headers=world[who]).status_code == 201
    mine = c.get("/api/v1/labels/mine", headers=world["ann"]).json()
    assert mine["count"] == 2
    ids = [l["id"] for l in mine["data"]]
    assert ids == sorted(ids, reverse=True)
    assert c.get(f"/api/v1/labels/mine?experiment_id={exp}&limit=1", headers=world["bob"]).json()["count"] == 1


@pytest.mark.parametrize(
    "payload, status",
    [
        (b'{"assignment_id": 1, "choice": "left"', 422),  # malformed JSON
        (b'{"assignment_id": 1, "choice": "better"}', 422),  # unknown choice
        (b'{"assignment_id": "x", "choice": "left"}', 422),
        (b'{"choice": "left"}', 422),
        (b'{"assignment_id": 1, "choice": "left", "response_ms": -5}', 422),
        (b"[]", 422),
        (b'{"assignment_id": 99999, "choice": "left"}', 404),  # unknown assignment
    ],
)
def test_bad_submissions_are_refused_and_store_nothing(world, payload, status):
    c = world["c"]
    c.get(f"/api/v1/experiments/{world['exp']}/next", headers=world["ann"])
    r = c.post("/api/v1/labels", content=payload, headers={**world["ann"], "content-type": "application/json"})
    assert r.status_code == status, r.text
    assert r.json()["detail"]
    assert stored_labels(world["url"]) == []


def test_foreign_assignment_and_label_look_missing(world):
    c, exp = world["c"], world["exp"]
    a = c.get(f"/api/v1/experiments/{exp}/next", headers=world["ann"]).json()["assignment"]
    r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}, headers=world["bob"])
    assert r.status_code == 404
    label = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}, headers=world["ann"]).json()
    assert c.put(f"/api/v1/labels/{label['id']}", json={"choice": "right"}, headers=world["bob"]).status_code == 404
    assert c.delete(f"/api/v1/labels/{label['id']}", headers=world["bob"]).status_code == 404
    assert c.get("/api/v1/labels/mine", headers=world["bob"]).json()["count"] == 0
    assert stored_labels(world["url"]) == [(world["ann_id"], "left")]


def test_expired_assignment_taken_by_someone_else_is_gone(world):
    c, exp, url = world["c"], world["exp"], world["url"]
    queue = c.get(f"/api/v1/experiments/{exp}/queue?n=5", headers=world["ann"]).json()["assignments"]
    with opened(url) as db, db.session() as s:  # ann walked away: her leases ran out
        s.execute(update(Assignment).values(expires_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=1)))
    b = c.get(f"/api/v1/experiments/{exp}/next", headers=world["bob"]).json()["assignment"]
    assert b["comparison_id"] == queue[0]["comparison_id"]
    r = c.post("/api/v1/labels", json={"assignment_id": queue[0]["assignment_id"], "choice": "left"}, headers=world["ann"])
    assert r.status_code == 410 and "expired" in r.json()["detail"]
    # An expired lease nobody took is still answerable.
    r = c.post("/api/v1/labels", json={"assignment_id": queue[1]["assignment_id"], "choice": "left"}, headers=world["ann"])
    assert r.status_code == 201
    assert stored_labels(url) == [(world["ann_id"], "left")]


def test_auth_missing_wrong_revoked_and_admin_only(world):
    c, exp = world["c"], world["exp"]
    assert c.get("/api/v1/me").status_code == 401
    assert c.get("/api/v1/me", headers=bearer("nope")).status_code == 401
    assert c.get("/api/v1/me", headers=world["ann"]).json()["name"] == "ann"
    for method, path in [
        ("post", "/api/v1/experiments"),
        ("get", "/api/v1/labellers"),
        ("post", "/api/v1/labellers"),
        ("get", f"/api/v1/experiments/{exp}/clips"),
        ("post", f"/api/v1/experiments/{exp}/clips"),
        ("get", f"/api/v1/experiments/{exp}/comparisons"),
        ("get", "/api/v1/labels/export"),
        ("patch", f"/api/v1/experiments/{exp}"),
    ]:
        r = c.request(method, path, headers=world["ann"], json={})
        assert r.status_code == 403, (method, path, r.status_code)
        assert c.request(method, path, json={}).status_code == 401
    with opened(world["url"]) as db, db.session() as s:
        s.execute(update(Labeller).where(Labeller.name == "ann").values(active=False))
    assert c.get("/api/v1/me", headers=world["ann"]).status_code == 401


def test_cookie_writes_need_the_csrf_header(world):
    c, exp = world["c"], world["exp"]
    assert c.get(f"/t/{world['ann_token']}", follow_redirects=False).status_code == 303  # the page's session
    csrf = re.search(r'<meta name="csrf-token" content="([^"]+)">', c.get(f"/label/{exp}").text).group(1)
    a = c.get(f"/api/v1/experiments/{exp}/next").json()["assignment"]  # reads need no CSRF token
    body = {"assignment_id": a["assignment_id"], "choice": "left"}
    r = c.post("/api/v1/labels", json=body)
    assert r.status_code == 403 and "X-CSRF-Token" in r.json()["detail"]
    assert c.post("/api/v1/labels", json=body, headers={"X-CSRF-Token": "wrong"}).status_code == 403
    assert stored_labels(world["url"]) == []
    assert c.post("/api/v1/labels", json=body, headers={"X-CSRF-Token": csrf}).status_code == 201


def test_body_over_the_limit_is_413(world):
    big = {"assignment_id": 1, "choice": "left", "pad": "x" * 1_100_000}
    r = world["c"].post("/api/v1/labels", json=big, headers=world["ann"])
    assert r.status_code == 413 and "PREFLAB_MAX_BODY_BYTES" in r.json()["detail"]


def test_labellers_see_only_active_experiments(world):
    c = world["c"]
    paused = seed(world["url"], 1, name="paused", status="paused")
    names = [e["name"] for e in c.get("/api/v1/experiments", headers=world["ann"]).json()["data"]]
    assert names == ["hopper"]
    assert c.get(f"/api/v1/experiments/{paused.experiment_id}", headers=world["ann"]).status_code == 404
    all_names = {e["name"] for e in c.get("/api/v1/experiments", headers=world["admin"]).json()["data"]}
    assert all_names == {"hopper", "paused"}
    for route in ("queue", "next", "progress"):
        r = c.get(f"/api/v1/experiments/{paused.experiment_id}/{route}", headers=world["ann"])
        # The same answer as for an experiment that does not exist.
        assert r.status_code == 404 and r.json() == {"detail": f"No experiment {paused.experiment_id}; list them with GET /api/v1/experiments."}, route
    # An admin sees it, with nothing to hand out while it is paused.
    assert c.get(f"/api/v1/experiments/{paused.experiment_id}/queue", headers=world["admin"]).json()["assignments"] == []


def _status(world, status):
    r = world["c"].patch(f"/api/v1/experiments/{world['exp']}", json={"status": status}, headers=world["admin"])
    assert r.status_code == 200


@pytest.mark.parametrize("closed", ["paused", "done"])
def test_a_closed_experiment_refuses_answers_changes_and_undos_and_stores_nothing(world, closed):
    c, exp, ann = world["c"], world["exp"], world["ann"]
    first, second = c.get(f"/api/v1/experiments/{exp}/queue?n=2", headers=ann).json()["assignments"]
    answered = c.post("/api/v1/labels", json={"assignment_id": first["assignment_id"], "choice": "left"}, headers=ann).json()
    _status(world, closed)
    before = stored_labels(world["url"])

    new = c.post("/api/v1/labels", json={"assignment_id": second["assignment_id"], "choice": "right"}, headers=ann)
    change = c.put(f"/api/v1/labels/{answered['id']}", json={"choice": "right"}, headers=ann)
    undo = c.delete(f"/api/v1/labels/{answered['id']}", headers=ann)
    for r in (new, change, undo):
        assert r.status_code == 409, r.text
        assert r.json()["code"] == f"experiment_{closed}" and f"experiment {exp} is" in r.json()["detail"]
    assert stored_labels(world["url"]) == before == [(world["ann_id"], "left")]
    # A retry of the answer stored before the pause is still the idempotent 200.
    repeat = c.post("/api/v1/labels", json={"assignment_id": first["assignment_id"], "choice": "left"}, headers=ann)
    assert repeat.status_code == 200 and repeat.json()["id"] == answered["id"]

    _status(world, "active")
    r = c.post("/api/v1/labels", json={"assignment_id": second["assignment_id"], "choice": "right"}, headers=ann)
    assert r.status_code == 201
    assert stored_labels(world["url"]) == [(world["ann_id"], "left"), (world["ann_id"], "right")]


def test_the_time_an_answer_was_given_is_kept_beside_the_time_it_was_stored(world):
    c, exp, ann = world["c"], world["exp"], world["ann"]
    first, second, third = c.get(f"/api/v1/experiments/{exp}/queue?n=3", headers=ann).json()["assignments"]
    given = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=7)  # answered offline 7 minutes ago
    r = c.post("/api/v1/labels", json={"assignment_id": first["assignment_id"], "choice": "left",
                                       "answered_at": given.isoformat()}, headers=ann)  # fmt: skip
    assert r.status_code == 201
    stored = dt.datetime.fromisoformat(r.json()["created_at"].replace("Z", "+00:00"))
    assert dt.datetime.fromisoformat(r.json()["answered_at"].replace("Z", "+00:00")) == given
    assert stored - given >= dt.timedelta(minutes=7)
    # Without a time zone the time means nothing: refused, nothing stored.
    naive = c.post("/api/v1/labels", json={"assignment_id": second["assignment_id"], "choice": "left",
                                           "answered_at": "2026-12-19T10:00:00"}, headers=ann)  # fmt: skip
    assert naive.status_code == 422 and naive.json()["detail"][0]["loc"] == ["body", "answered_at"]
    assert c.post("/api/v1/labels", json={"assignment_id": third["assignment_id"], "choice": "right"},
                  headers=ann).json()["answered_at"] is None  # fmt: skip
    export = [json.loads(line) for line in c.get(f"/api/v1/labels/export?experiment_id={exp}", headers=world["admin"]).text.splitlines()]
    assert [(row["choice"], row["answered_at"] is not None) for row in export] == [("left", True), ("right", False)]
    assert dt.datetime.fromisoformat(export[0]["answered_at"].replace("Z", "+00:00")) == given
