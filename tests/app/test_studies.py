"""Study links on SQLite and PostgreSQL: the admin API, and a participant's way through
``/s/<slug>`` (ids checked, consent before any pair, the quota, the completion code or
redirect, a closed study, the rate limit), with the browser's cookies and CSRF token."""

from __future__ import annotations

import csv
import io
import re
from urllib.parse import parse_qs, urlsplit

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.db import Database
from app.main import create_app
from app.models import Labeller, Participant, Study
from app.settings import Settings
from app.studies.ratelimit import JoinLimiter
from tests.app.api_support import add_labeller, bearer, opened, seed

PID = "5f1e2d3c4b5a69788796a5b4"  # the shape of a Prolific id


def make_client(url: str, tmp_path, *, ip: str = "203.0.113.7", **settings: object) -> TestClient:
    """An in-process app on a migrated database; ``ip`` is the client address it sees."""
    s = Settings(database_url=url, data_dir=tmp_path / "data", dev=True, secret="test-secret", **settings)  # type: ignore[arg-type]
    return TestClient(create_app(s, Database(s, url=url)), client=(ip, 40000), follow_redirects=False)


@pytest.fixture
def admin(migrated_url):
    return bearer(add_labeller(migrated_url, "ops", role="admin")[1])


def new_study(api: TestClient, admin: dict, experiment_id: int, **fields: object) -> dict:
    body = {"quota": 2, "completion_code": "C0DE-42", "instructions": "Watch both clips.\nPick the better hop.",
            "consent": "Your answers are kept with your id.", **fields}
    r = api.post(f"/api/v1/experiments/{experiment_id}/studies", json=body, headers=admin)
    assert r.status_code == 201, r.text
    return r.json()


def meta_csrf(html: str) -> str:
    m = re.search(r'<meta name="csrf-token" content="([^"]+)">', html)
    assert m, "no csrf-token meta"
    return m.group(1)


def participants(url: str, study_id: int) -> list[Participant]:
    with opened(url) as db, db.read_session() as s:
        rows = list(s.scalars(select(Participant).where(Participant.study_id == study_id).order_by(Participant.id)))
        s.expunge_all()
    return rows


def labeller_count(url: str) -> int:
    with opened(url) as db, db.read_session() as s:
        return s.scalar(select(func.count()).select_from(Labeller))


def consent(api: TestClient, study: dict) -> None:
    page = api.get(study["path"])
    assert page.status_code == 200 and "Before you start" in page.text, page.text
    r = api.post(f"{study['path']}/consent", data={"csrf": meta_csrf(page.text), "agree": "yes"})
    assert r.status_code == 303, r.text


def answer_all(api: TestClient, experiment_id: int, choice: str = "left") -> int:
    """Answer every pair the queue gives now; returns how many."""
    page = api.get(f"/label/{experiment_id}")
    assert page.status_code == 200, page.text
    headers = {"X-CSRF-Token": meta_csrf(page.text)}
    q = api.get(f"/api/v1/experiments/{experiment_id}/queue", params={"n": 5}).json()
    for a in q["assignments"]:
        r = api.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice}, headers=headers)
        assert r.status_code == 201, r.text
    return len(q["assignments"])


# --- the admin API ----------------------------------------------------------------------


def test_admin_creates_lists_reads_and_closes_a_study(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 2)
    _, labeller_token = add_labeller(migrated_url, "alice")
    with make_client(migrated_url, tmp_path) as api:
        study = new_study(api, admin, exp.experiment_id)
        assert study["path"] == f"/s/{study['slug']}" and len(study["slug"]) >= 22
        assert (study["participant_param"], study["study_param"], study["session_param"]) == (
            "PROLIFIC_PID", "STUDY_ID", "SESSION_ID")
        assert study["status"] == "open" and study["participants"] == 0
        other = new_study(api, admin, exp.experiment_id, completion_code=None,
                          completion_url="https://app.prolific.com/submissions/complete?cc=FIXED")
        assert other["slug"] != study["slug"]

        listed = api.get(f"/api/v1/experiments/{exp.experiment_id}/studies", headers=admin).json()
        assert [s["id"] for s in listed["data"]] == [other["id"], study["id"]] and listed["count"] == 2
        assert api.get(f"/api/v1/studies/{study['id']}", headers=admin).json()["quota"] == 2

        closed = api.patch(f"/api/v1/studies/{study['id']}", json={"status": "closed", "quota": 3}, headers=admin)
        assert closed.status_code == 200, closed.text
        assert closed.json()["status"] == "closed" and closed.json()["closed_at"] and closed.json()["quota"] == 3
        reopened = api.patch(f"/api/v1/studies/{study['id']}", json={"status": "open"}, headers=admin).json()
        assert reopened["status"] == "open" and reopened["closed_at"] is None

        # Labellers may not; unknown ids are 404s.
        path = f"/api/v1/experiments/{exp.experiment_id}/studies"
        assert api.post(path, json={"quota": 1, "completion_code": "X"}, headers=bearer(labeller_token)).status_code == 403
        assert api.get(path, headers=bearer(labeller_token)).status_code == 403
        assert api.post("/api/v1/experiments/999/studies", json={"quota": 1, "completion_code": "X"},
                        headers=admin).status_code == 404
        assert api.get("/api/v1/studies/999", headers=admin).status_code == 404


@pytest.mark.parametrize(
    ("body", "says"),
    [
        ({"quota": 2}, "completion_code, completion_url or both"),
        ({"quota": 0, "completion_code": "X"}, "greater than or equal to 1"),
        ({"quota": 2, "completion_url": "javascript:alert(1)"}, "http:// or https://"),
        ({"quota": 2, "completion_url": "https://example.org/done?cc={code}"}, "no completion_code"),
        ({"quota": 2, "completion_code": "has space"}, "pattern"),
        ({"quota": 2, "completion_code": "X", "participant_param": "bad-name"}, "pattern"),
        ({"quota": 2, "completion_code": "X", "consent": "a\x00b"}, "NUL character"),
        ({"quota": 2, "completion_code": "X", "instructions": "x" * 20_001}, "at most 20000 characters"),
    ],
)
def test_a_study_that_could_not_work_is_refused(migrated_url, tmp_path, admin, body, says):
    exp = seed(migrated_url, 1)
    with make_client(migrated_url, tmp_path) as api:
        r = api.post(f"/api/v1/experiments/{exp.experiment_id}/studies", json=body, headers=admin)
        assert r.status_code == 422 and says in r.text, r.text
        assert api.get(f"/api/v1/experiments/{exp.experiment_id}/studies", headers=admin).json()["count"] == 0


def test_patch_refuses_to_leave_a_study_without_a_completion(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 1)
    with make_client(migrated_url, tmp_path) as api:
        study = new_study(api, admin, exp.experiment_id)
        r = api.patch(f"/api/v1/studies/{study['id']}", json={"completion_code": None}, headers=admin)
        assert r.status_code == 422 and "completion_code, completion_url or both" in r.text
        r = api.patch(f"/api/v1/studies/{study['id']}", json={"quota": None}, headers=admin)
        assert r.status_code == 422 and "may not be null" in r.text
        assert api.get(f"/api/v1/studies/{study['id']}", headers=admin).json()["completion_code"] == "C0DE-42"


# --- a participant's way through the link -----------------------------------------------


def test_participant_consents_labels_their_quota_and_gets_the_code_ever_after(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 6)
    with make_client(migrated_url, tmp_path) as ops, make_client(migrated_url, tmp_path) as api:
        study = new_study(ops, admin, exp.experiment_id, quota=3)
        page = api.get(study["path"], params={"PROLIFIC_PID": PID, "STUDY_ID": "st1", "SESSION_ID": "se1"})
        assert page.status_code == 200, page.text
        assert "Watch both clips.\nPick the better hop." in page.text and "Your answers are kept with your id." in page.text
        assert page.headers["referrer-policy"] == "no-referrer"
        [p] = participants(migrated_url, study["id"])
        assert (p.external_id, p.external_study_id, p.external_session_id) == (PID, "st1", "se1")
        assert p.consented_at is None and p.completed_at is None

        # Nothing before consent: no pairs, and the labelling page sends them back to the link.
        q = api.get(f"/api/v1/experiments/{exp.experiment_id}/queue", params={"n": 3}).json()
        assert q["assignments"] == [] and q["progress"]["quota_remaining"] == 3
        assert api.get(f"/label/{exp.experiment_id}").headers["location"] == study["path"]
        assert api.get("/").headers["location"] == study["path"]
        # The consent form needs the page's CSRF token and the box ticked.
        assert api.post(f"{study['path']}/consent", data={"agree": "yes"}).status_code == 400
        unticked = api.post(f"{study['path']}/consent", data={"csrf": meta_csrf(page.text)})
        assert unticked.status_code == 400 and "Tick the box" in unticked.text
        assert participants(migrated_url, study["id"])[0].consented_at is None
        consent(api, study)
        assert participants(migrated_url, study["id"])[0].consented_at is not None
        assert api.get(study["path"]).headers["location"] == f"/label/{exp.experiment_id}"

        label_page = api.get(f"/label/{exp.experiment_id}")
        assert f'data-study-url="{study["path"]}"' in label_page.text and "Left to do" in label_page.text
        # Never more pairs than the quota needs; skips do not count towards it.
        q = api.get(f"/api/v1/experiments/{exp.experiment_id}/queue", params={"n": 5}).json()
        assert len(q["assignments"]) == 3
        csrf = {"X-CSRF-Token": meta_csrf(label_page.text)}
        first, *rest = q["assignments"]
        api.post("/api/v1/labels", json={"assignment_id": first["assignment_id"], "choice": "skip"}, headers=csrf)
        for a in rest:
            r = api.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"}, headers=csrf)
            assert r.status_code == 201, r.text
        q = api.get(f"/api/v1/experiments/{exp.experiment_id}/queue", params={"n": 5}).json()
        assert len(q["assignments"]) == 1 and q["progress"]["quota_remaining"] == 1
        r = api.post("/api/v1/labels", json={"assignment_id": q["assignments"][0]["assignment_id"], "choice": "equal"},
                     headers=csrf)
        assert r.status_code == 201
        q = api.get(f"/api/v1/experiments/{exp.experiment_id}/queue", params={"n": 5}).json()
        assert q["assignments"] == [] and q["progress"]["quota_remaining"] == 0
        assert participants(migrated_url, study["id"])[0].completed_at is not None

        done = api.get(study["path"])
        assert done.status_code == 200 and 'id="completion-code">C0DE-42<' in done.text
        assert api.get(f"/label/{exp.experiment_id}").headers["location"] == study["path"]
        # Revisiting the link (from the platform, with the id) shows the code again, never pairs.
        again = api.get(study["path"], params={"PROLIFIC_PID": PID})
        assert again.status_code == 200 and "C0DE-42" in again.text
        assert api.get(f"/api/v1/experiments/{exp.experiment_id}/queue").json()["assignments"] == []

        # The operator sees who did what, and the export traces each label to the platform id.
        seen = ops.get(f"/api/v1/studies/{study['id']}/participants", headers=admin).json()
        assert seen["count"] == 1 and seen["data"][0]["external_id"] == PID and seen["data"][0]["usable_labels"] == 3
        counts = ops.get(f"/api/v1/studies/{study['id']}", headers=admin).json()
        assert (counts["participants"], counts["consented"], counts["completed"]) == (1, 1, 1)
        exported = ops.get("/api/v1/labels/export", params={"format": "csv"}, headers=admin).text
        rows = list(csv.DictReader(io.StringIO(exported)))
        assert len(rows) == 4 and {r["participant_id"] for r in rows} == {PID}
        assert {r["study_id"] for r in rows} == {str(study["id"])}
        assert list(rows[0])[:17] == ["schema_version", "label_id", "experiment_id", "comparison_id", "labeller_id",
                                      "labeller", "left_clip_id", "right_clip_id", "chosen_clip_id", "choice",
                                      "response_ms", "created_at", "updated_at", "answered_at", "clip_a_id",
                                      "clip_b_id", "round_index"]


def test_the_redirect_variant_sends_a_finished_participant_to_the_platform_with_the_code(
    migrated_url, tmp_path, admin
):
    exp = seed(migrated_url, 2)
    with make_client(migrated_url, tmp_path) as ops, make_client(migrated_url, tmp_path) as api:
        study = new_study(ops, admin, exp.experiment_id, quota=1, completion_code="A&B1",
                          completion_url="https://app.prolific.com/submissions/complete?cc={code}")
        api.get(study["path"], params={"PROLIFIC_PID": PID})
        consent(api, study)
        assert answer_all(api, exp.experiment_id) == 1
        done = api.get(study["path"])
        assert done.status_code == 303
        target = urlsplit(done.headers["location"])
        assert (target.netloc, target.path) == ("app.prolific.com", "/submissions/complete")
        assert parse_qs(target.query) == {"cc": ["A&B1"]}  # the code URL-encoded into {code}
        assert api.get(study["path"], params={"PROLIFIC_PID": PID}).status_code == 303


def test_the_same_id_finds_the_same_labeller_and_ids_are_per_study(migrated_url, tmp_path, admin):
    one = seed(migrated_url, 3, name="one")
    two = seed(migrated_url, 3, name="two")
    with make_client(migrated_url, tmp_path) as ops:
        a = new_study(ops, admin, one.experiment_id)
        b = new_study(ops, admin, two.experiment_id)
    before = labeller_count(migrated_url)
    for _ in range(2):  # two browsers, the same participant
        with make_client(migrated_url, tmp_path) as api:
            assert api.get(a["path"], params={"PROLIFIC_PID": PID}).status_code == 200
    with make_client(migrated_url, tmp_path) as api:
        assert api.get(b["path"], params={"PROLIFIC_PID": PID}).status_code == 200
        consent(api, b)
        # A participant of study b gets nothing in study a's experiment, and is sent back.
        assert api.get(f"/api/v1/experiments/{one.experiment_id}/queue").json()["assignments"] == []
        assert api.get(f"/label/{one.experiment_id}").headers["location"] == b["path"]
        assert len(api.get(f"/api/v1/experiments/{two.experiment_id}/queue").json()["assignments"]) == 2
        # Nor do they see other experiments at all.
        listed = api.get("/api/v1/experiments").json()
        assert [e["id"] for e in listed["data"]] == [two.experiment_id]
        assert api.get(f"/api/v1/experiments/{one.experiment_id}").status_code == 404
        assert api.get(f"/api/v1/experiments/{two.experiment_id}").status_code == 200
    [pa] = participants(migrated_url, a["id"])
    [pb] = participants(migrated_url, b["id"])
    assert pa.labeller_id != pb.labeller_id
    assert labeller_count(migrated_url) == before + 2


@pytest.mark.parametrize(
    ("query", "status", "says"),
    [
        ({}, 400, "needs your participant id in its PROLIFIC_PID parameter"),
        ({"PROLIFIC_PID": ""}, 400, "needs your participant id"),
        ({"PROLIFIC_PID": "x" * 65}, 400, "longer than 64 characters"),
        ({"PROLIFIC_PID": "<script>alert(1)</script>"}, 400, "not a valid id"),
        ({"PROLIFIC_PID": "a b"}, 400, "not a valid id"),
        ({"PROLIFIC_PID": PID, "SESSION_ID": "$(rm)"}, 400, "SESSION_ID in this link is not a valid id"),
        ([("PROLIFIC_PID", "a1"), ("PROLIFIC_PID", "b2")], 400, "more than once"),
    ],
)
def test_a_bad_participant_id_gets_a_clear_page_and_stores_nothing(migrated_url, tmp_path, admin, query, status, says):
    exp = seed(migrated_url, 1)
    with make_client(migrated_url, tmp_path) as api:
        study = new_study(api, admin, exp.experiment_id)
        before = labeller_count(migrated_url)
        r = api.get(study["path"], params=query)
        assert r.status_code == status and says in r.text, r.text
        assert "<script>alert" not in r.text
        assert participants(migrated_url, study["id"]) == [] and labeller_count(migrated_url) == before
        assert "preflab_session" not in r.cookies


def test_an_unknown_link_is_a_404_page(migrated_url, tmp_path):
    with make_client(migrated_url, tmp_path) as api:
        for slug in ("A" * 22, "short", "x" * 80):
            r = api.get(f"/s/{slug}", params={"PROLIFIC_PID": PID})
            assert r.status_code == 404 and "Study link not found" in r.text


def test_configured_parameter_names_are_read(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 1)
    with make_client(migrated_url, tmp_path) as api:
        study = new_study(api, admin, exp.experiment_id, participant_param="workerId", study_param=None,
                          session_param="assignmentId")
        assert api.get(study["path"], params={"PROLIFIC_PID": PID}).status_code == 400
        assert api.get(study["path"], params={"workerId": "A1B2C3D4E5", "assignmentId": "3XYZ"}).status_code == 200
        assert (study["participant_param"], study["study_param"], study["session_param"]) == (
            "workerId", None, "assignmentId")
        [p] = participants(migrated_url, study["id"])
        assert (p.external_id, p.external_study_id, p.external_session_id) == ("A1B2C3D4E5", None, "3XYZ")


def test_a_closed_study_takes_no_one_new_and_gives_no_pairs_but_shows_done_ones_their_code(
    migrated_url, tmp_path, admin
):
    exp = seed(migrated_url, 4, labels_wanted=2)  # pairs left for the one midway, whatever the other did
    with make_client(migrated_url, tmp_path) as ops, make_client(migrated_url, tmp_path) as done, \
            make_client(migrated_url, tmp_path) as midway:
        study = new_study(ops, admin, exp.experiment_id, quota=1)
        done.get(study["path"], params={"PROLIFIC_PID": "done1"})
        consent(done, study)
        answer_all(done, exp.experiment_id)
        midway.get(study["path"], params={"PROLIFIC_PID": "midway1"})
        consent(midway, study)
        assert ops.patch(f"/api/v1/studies/{study['id']}", json={"status": "closed"}, headers=admin).status_code == 200

        with make_client(migrated_url, tmp_path) as newcomer:
            r = newcomer.get(study["path"], params={"PROLIFIC_PID": "new1"})
            assert r.status_code == 410 and "This study is closed" in r.text
        assert [p.external_id for p in participants(migrated_url, study["id"])] == ["done1", "midway1"]
        r = midway.get(study["path"], params={"PROLIFIC_PID": "midway1"})
        assert r.status_code == 410
        q = midway.get(f"/api/v1/experiments/{exp.experiment_id}/queue").json()
        assert q["assignments"] == [] and q["progress"]["quota_remaining"] == 0
        assert "C0DE-42" in done.get(study["path"], params={"PROLIFIC_PID": "done1"}).text


def test_new_participants_are_rate_limited_per_address_and_per_study(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 1)
    limits = {"study_joins_per_minute_per_ip": 2, "study_joins_per_minute_per_study": 3}
    with make_client(migrated_url, tmp_path, **limits) as api:
        study = new_study(api, admin, exp.experiment_id)
        for k in range(2):
            assert api.get(study["path"], params={"PROLIFIC_PID": f"p{k}"}).status_code == 200
        r = api.get(study["path"], params={"PROLIFIC_PID": "p2"})
        assert r.status_code == 429 and "from your network" in r.text and 1 <= int(r.headers["retry-after"]) <= 60
        # Someone who already joined is not held back; refused joins stored nothing.
        assert api.get(study["path"], params={"PROLIFIC_PID": "p0"}).status_code == 200
        assert len(participants(migrated_url, study["id"])) == 2
        # The study's own limit holds across addresses (the app's limiter is shared by clients).
        other = TestClient(api.app, client=("198.51.100.9", 40000), follow_redirects=False)
        assert other.get(study["path"], params={"PROLIFIC_PID": "q0"}).status_code == 200
        r = other.get(study["path"], params={"PROLIFIC_PID": "q1"})
        assert r.status_code == 429 and "in this study" in r.text
        assert len(participants(migrated_url, study["id"])) == 3


def test_the_limiter_forgets_joins_older_than_a_minute():
    now = [1000.0]
    limiter = JoinLimiter(per_ip=2, per_study=100, clock=lambda: now[0])
    assert limiter.admit("a", 1) == (0.0, "")
    now[0] += 30
    assert limiter.admit("a", 1) == (0.0, "")
    wait, which = limiter.admit("a", 1)
    assert which == "address" and wait == pytest.approx(30.0)
    assert limiter.admit("b", 1) == (0.0, "")  # another address is not held back
    now[0] += 30.5
    assert limiter.admit("a", 1) == (0.0, "")


def test_log_lines_show_a_study_links_path_but_never_the_participant_id(caplog):
    import logging

    from app.logredact import install_log_redaction

    install_log_redaction()
    line = f"/s/N1fBeqPNJ1sGiLALU219XQ?PROLIFIC_PID={PID}&STUDY_ID=st&SESSION_ID=se"
    with caplog.at_level(logging.INFO, logger="uvicorn.access"):
        logging.getLogger("uvicorn.access").info('%s - "%s %s HTTP/%s" %d', "127.0.0.1:1", "GET", line, "1.1", 200)
    [record] = caplog.records
    assert record.args[2] == "/s/N1fBeqPNJ1sGiLALU219XQ?[redacted]" and PID not in record.getMessage()
    # Without a query there is nothing to hide; other paths are untouched.
    with caplog.at_level(logging.INFO, logger="uvicorn.access"):
        logging.getLogger("uvicorn.access").info("%s", "/s/N1fBeqPNJ1sGiLALU219XQ/consent /label/3?x=1")
    assert caplog.records[-1].getMessage() == "/s/N1fBeqPNJ1sGiLALU219XQ/consent /label/3?x=1"


def test_a_paused_experiment_asks_participants_to_come_back_later(migrated_url, tmp_path, admin):
    exp = seed(migrated_url, 2)
    with make_client(migrated_url, tmp_path) as ops, make_client(migrated_url, tmp_path) as api:
        study = new_study(ops, admin, exp.experiment_id)
        api.get(study["path"], params={"PROLIFIC_PID": PID})
        consent(api, study)
        ops.patch(f"/api/v1/experiments/{exp.experiment_id}", json={"status": "paused"}, headers=admin)
        r = api.get(study["path"], params={"PROLIFIC_PID": PID})
        assert r.status_code == 503 and "The study is paused" in r.text and r.headers["retry-after"] == "120"
        ops.patch(f"/api/v1/experiments/{exp.experiment_id}", json={"status": "active"}, headers=admin)
        assert api.get(study["path"]).headers["location"] == f"/label/{exp.experiment_id}"
