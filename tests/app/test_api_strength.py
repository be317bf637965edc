"""How much better (a label's ``strength``) through the API: in-process on SQLite and
PostgreSQL for the rules and refusals, and over real HTTP (uvicorn) on both for answer,
repeat, change, undo, relabel and the three export formats."""

from __future__ import annotations

import csv
import io
import json

import httpx
import pytest
from sqlalchemy import select

from app.models import Label
from tests.app.api_support import bearer, experiment, opened
from tests.conftest import make_admin


def stored(url: str) -> list[tuple[str, str | None]]:
    with opened(url) as db, db.read_session() as s:
        return [(label.choice, label.strength) for label in s.scalars(select(Label).order_by(Label.id))]


def next_assignment(c, exp: int, h: dict) -> dict:
    return c.get(f"/api/v1/experiments/{exp}/next", headers=h).json()["assignment"]


def msg(r) -> str:
    """The message of FastAPI's 422 (a list of {loc, msg, type})."""
    assert r.status_code == 422, r.text
    return " ".join(e["msg"] for e in r.json()["detail"])


def test_strength_is_taken_where_asked_and_is_part_of_the_answer(api):
    c, admin, ann, url = api
    exp, _ = experiment(c, admin, 3, config={"preference_strength": True})
    assert c.get(f"/api/v1/experiments/{exp}", headers=ann).json()["preference_strength"] is True
    a = next_assignment(c, exp, ann)
    body = {"assignment_id": a["assignment_id"], "choice": "left", "strength": "slightly"}
    r = c.post("/api/v1/labels", json=body, headers=ann)
    assert r.status_code == 201 and r.json()["strength"] == "slightly", r.text
    label = r.json()
    assert c.post("/api/v1/labels", json=body, headers=ann).status_code == 200  # the same answer: a repeat
    # The same choice with another strength (or none) is another answer: 409, use PUT.
    for other in ({**body, "strength": "much"}, {k: v for k, v in body.items() if k != "strength"}):
        r = c.post("/api/v1/labels", json=other, headers=ann)
        assert r.status_code == 409 and "'left (slightly)'" in r.json()["detail"], r.text
    assert stored(url) == [("left", "slightly")]

    # PUT replaces the answer, strength included: none given clears it.
    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "right", "strength": "much"}, headers=ann)
    assert r.status_code == 200 and (r.json()["choice"], r.json()["strength"]) == ("right", "much")
    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "equal"}, headers=ann)
    assert r.status_code == 200 and r.json()["strength"] is None
    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "equal", "strength": "slightly"}, headers=ann)
    assert "'equal' answers have no strength" in msg(r)
    assert stored(url) == [("equal", None)]

    # Undo, then the pair answered again with a strength.
    undone = c.delete(f"/api/v1/labels/{label['id']}", headers=ann).json()
    again = {"assignment_id": undone["assignment"]["assignment_id"], "choice": "right", "strength": "slightly"}
    assert c.post("/api/v1/labels", json=again, headers=ann).json()["strength"] == "slightly"
    # An answer without a strength is taken (a client that does not know of strengths).
    b = next_assignment(c, exp, ann)
    r = c.post("/api/v1/labels", json={"assignment_id": b["assignment_id"], "choice": "left"}, headers=ann)
    assert r.status_code == 201 and r.json()["strength"] is None
    assert stored(url) == [("right", "slightly"), ("left", None)]


@pytest.mark.parametrize(
    "extra, says",
    [
        ({"choice": "equal", "strength": "much"}, "'equal' answers have no strength"),
        ({"choice": "cant_tell", "strength": "slightly"}, "'cant_tell' answers have no strength"),
        ({"choice": "skip", "strength": "much"}, "'skip' answers have no strength"),
        ({"choice": "left", "strength": "very"}, "'much' or 'slightly'"),
        ({"choice": "left", "strength": 1}, "'much' or 'slightly'"),
    ],
)
def test_a_strength_that_cannot_be_is_refused_and_stores_nothing(api, extra, says):
    c, admin, ann, url = api
    exp, _ = experiment(c, admin, 1, config={"preference_strength": True})
    a = next_assignment(c, exp, ann)
    r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], **extra}, headers=ann)
    assert says in msg(r)
    assert stored(url) == []


def test_an_experiment_that_does_not_ask_refuses_a_strength_until_it_asks(api):
    c, admin, ann, url = api
    exp, _ = experiment(c, admin, 2)
    assert c.get(f"/api/v1/experiments/{exp}", headers=ann).json()["preference_strength"] is False
    a = next_assignment(c, exp, ann)
    body = {"assignment_id": a["assignment_id"], "choice": "left", "strength": "much"}
    r = c.post("/api/v1/labels", json=body, headers=ann)
    assert f"experiment {exp} does not ask how much better" in msg(r)
    assert r.json()["detail"][0]["loc"] == ["body", "strength"]
    assert stored(url) == []
    label = c.post("/api/v1/labels", json={**body, "strength": None}, headers=ann).json()
    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "left", "strength": "slightly"}, headers=ann)
    assert "does not ask how much better" in msg(r)
    assert stored(url) == [("left", None)]

    # The operator turns it on: the next answer may say how much.
    c.patch(f"/api/v1/experiments/{exp}", json={"config": {"preference_strength": True}}, headers=admin).raise_for_status()
    r = c.put(f"/api/v1/labels/{label['id']}", json={"choice": "left", "strength": "slightly"}, headers=ann)
    assert r.status_code == 200 and r.json()["strength"] == "slightly"
    assert stored(url) == [("left", "slightly")]


def test_strength_over_http_answer_undo_relabel_and_export(live_server):
    base = live_server.url
    admin = bearer(make_admin(live_server.database_url))
    with httpx.Client(base_url=base, headers=admin, timeout=30) as c:
        exp, _ = experiment(c, admin, 3, config={"preference_strength": True})
        token = c.post("/api/v1/labellers", json={"name": "lab"}).raise_for_status().json()["token"]
    with httpx.Client(base_url=base, headers=bearer(token), timeout=30) as c:
        answers = [("left", "slightly"), ("right", "much"), ("equal", None)]
        labels = []
        for choice, strength in answers:
            a = c.get(f"/api/v1/experiments/{exp}/next").json()["assignment"]
            r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice, "strength": strength})
            assert r.status_code == 201 and r.json()["strength"] == strength, r.text
            labels.append(r.json())
        r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "equal", "strength": "much"})
        assert r.status_code == 422 and "no strength" in r.text
        # Undo the "slightly", answer that pair again with "much".
        undone = c.delete(f"/api/v1/labels/{labels[0]['id']}").json()
        assert undone["assignment"]["comparison_id"] == labels[0]["comparison_id"]
        relabel = c.post("/api/v1/labels", json={"assignment_id": undone["assignment"]["assignment_id"],
                                                 "choice": "left", "strength": "much"}).json()
        assert relabel["strength"] == "much" and relabel["id"] != labels[0]["id"]
        mine = c.get("/api/v1/labels/mine", params={"experiment_id": exp}).json()["data"]
        assert sorted((x["choice"], x["strength"]) for x in mine) == [("equal", None), ("left", "much"), ("right", "much")]
        c.put(f"/api/v1/labels/{labels[1]['id']}", json={"choice": "right", "strength": "slightly"}).raise_for_status()

    want = {labels[1]["id"]: ("right", "slightly"), labels[2]["id"]: ("equal", None), relabel["id"]: ("left", "much")}
    with httpx.Client(base_url=base, headers=admin, timeout=30) as c:
        params = {"experiment_id": exp}
        jsonl = [json.loads(line) for line in c.get("/api/v1/labels/export", params={**params, "format": "jsonl"}).text.splitlines()]
        array = c.get("/api/v1/labels/export", params={**params, "format": "json"}).json()
        rows = list(csv.DictReader(io.StringIO(c.get("/api/v1/labels/export", params={**params, "format": "csv"}).text)))
    assert {x["label_id"]: (x["choice"], x["strength"]) for x in jsonl} == want
    assert {x["label_id"]: (x["choice"], x["strength"]) for x in array} == want
    assert {int(x["label_id"]): (x["choice"], x["strength"] or None) for x in rows} == want
