"""Study links in Debian's headless Chromium against a real uvicorn and real clips: what a
participant from a study platform would notice, from the link to the completion code.

Screenshots land in test-artifacts/.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import select

from app.db import Database
from app.models import Label, Participant
from app.settings import Settings

from .conftest import seed
from .test_labelling_page import wait_new_pair

pytestmark = pytest.mark.browser

PID = "60a1b2c3d4e5f60718293a4b"


def create_study(server, admin: dict[str, str], experiment_id: int, **fields: object) -> dict:
    body = {
        "quota": 2,
        "completion_code": "CQ7X2",
        "instructions": "Watch both clips.\nPress the arrow key of the better hop.",
        "consent": "Your answers are stored with your Prolific id.",
        **fields,
    }
    r = httpx.post(f"{server.url}/api/v1/experiments/{experiment_id}/studies", json=body, headers=admin, timeout=10)
    assert r.status_code == 201, r.text
    return r.json()


def participant_rows(database_url: str, study_id: int) -> list[tuple[Participant, list[Label]]]:
    db = Database(Settings(), url=database_url)
    try:
        with db.read_session() as s:
            rows = []
            for p in s.scalars(select(Participant).where(Participant.study_id == study_id).order_by(Participant.id)):
                rows.append((p, list(s.scalars(select(Label).where(Label.labeller_id == p.labeller_id)))))
            s.expunge_all()
    finally:
        db.dispose()
    return rows


def consent_and_start(page, server, study: dict, experiment_id: int) -> None:
    page.goto(f"{server.url}{study['path']}?PROLIFIC_PID={PID}&STUDY_ID=st-1&SESSION_ID=se-1")
    assert page.locator("#study-instructions").inner_text() == study["instructions"]
    assert page.locator("#study-consent").inner_text() == study["consent"]
    # The box must be ticked: the browser does not send the form without it.
    page.locator("#consent-submit").click()
    page.wait_for_timeout(300)
    assert page.url.endswith(f"{study['path']}?PROLIFIC_PID={PID}&STUDY_ID=st-1&SESSION_ID=se-1")
    page.locator("#agree").check()
    page.locator("#consent-submit").click()
    page.wait_for_url(f"**/label/{experiment_id}")


def test_study_link_consent_labelling_then_the_completion_code(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3), (4, 5), (6, 7)])
    study = create_study(server, s.admin, s.experiment_id)

    page.goto(f"{server.url}{study['path']}?PROLIFIC_PID={PID}&STUDY_ID=st-1&SESSION_ID=se-1")
    page.screenshot(path=str(artifacts / "study-consent.png"), full_page=True)
    [(p, labels)] = participant_rows(server.database_url, study["id"])
    assert p.external_id == PID and p.consented_at is None and labels == []
    consent_and_start(page, server, study, s.experiment_id)
    assert participant_rows(server.database_url, study["id"])[0][0].consented_at is not None

    first = wait_new_pair(page)
    page.wait_for_function("() => document.getElementById('quota-remaining').textContent === '2'")
    # Nothing of anyone else: not the operator's labeller, not the admin.
    html = page.content()
    assert "labeller-hopper-test" not in html and "admin-hopper-test" not in html
    page.screenshot(path=str(artifacts / "study-labelling.png"))
    page.keyboard.press("s")  # a skip is kept but is not a usable label
    second = wait_new_pair(page, first["comparisonId"])
    page.keyboard.press("ArrowLeft")
    third = wait_new_pair(page, second["comparisonId"])
    page.wait_for_function("() => document.getElementById('quota-remaining').textContent === '1'")
    page.keyboard.press("ArrowRight")

    # The quota is met once that answer is saved: the page goes to the completion code.
    page.wait_for_url(f"**{study['path']}", timeout=15_000)
    assert page.locator("#completion-code").inner_text() == "CQ7X2"
    page.screenshot(path=str(artifacts / "study-done.png"))
    [(p, labels)] = participant_rows(server.database_url, study["id"])
    assert p.completed_at is not None and (p.external_study_id, p.external_session_id) == ("st-1", "se-1")
    assert sorted((lab.comparison_id, lab.choice) for lab in labels) == sorted(
        [(first["comparisonId"], "skip"), (second["comparisonId"], "left"), (third["comparisonId"], "right")]
    )

    # Coming back, from the platform or to the labelling page, shows the code again, never pairs.
    page.goto(f"{server.url}{study['path']}?PROLIFIC_PID={PID}")
    assert page.locator("#completion-code").inner_text() == "CQ7X2"
    page.goto(f"{server.url}/label/{s.experiment_id}")
    assert page.url.endswith(study["path"]) and page.locator("#completion-code").is_visible()
    assert len(participant_rows(server.database_url, study["id"])[0][1]) == 3
    assert page.js_errors == []


def test_study_link_redirects_a_finished_participant_to_the_completion_url(
    sqlite_live_server, clip_files, page
):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3)])
    # The server's own /healthz stands in for the platform's completion page.
    study = create_study(server, s.admin, s.experiment_id, quota=1, completion_url=f"{server.url}/healthz?cc={{code}}")
    consent_and_start(page, server, study, s.experiment_id)
    wait_new_pair(page)
    page.keyboard.press("ArrowUp")  # equal: usable
    page.wait_for_url(f"{server.url}/healthz?cc=CQ7X2", timeout=15_000)
    assert '"ok"' in page.content()
    [(p, labels)] = participant_rows(server.database_url, study["id"])
    assert p.completed_at is not None and [lab.choice for lab in labels] == ["equal"]


def test_a_bad_participant_id_shows_a_clear_page(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1)])
    study = create_study(server, s.admin, s.experiment_id)
    response = page.goto(f"{server.url}{study['path']}")
    assert response.status == 400
    assert page.locator("#study-title").inner_text() == "This link is incomplete"
    assert "PROLIFIC_PID" in page.locator("#study-message").inner_text()
    page.screenshot(path=str(artifacts / "study-bad-id.png"))
    for bad in ("x" * 65, "%3Cb%3Ebold%3C%2Fb%3E"):
        response = page.goto(f"{server.url}{study['path']}?PROLIFIC_PID={bad}")
        assert response.status == 400 and page.locator("b").count() == 0
        assert "not a valid id" in page.locator("#study-message").inner_text() or "longer than 64" in page.content()
    assert participant_rows(server.database_url, study["id"]) == []
    assert page.goto(f"{server.url}/s/{'Z' * 22}?PROLIFIC_PID={PID}").status == 404
    assert page.locator("#study-title").inner_text() == "Study link not found"


@pytest.fixture
def limited_server(sqlite_url, tmp_path) -> Iterator[object]:
    from tests.conftest import start_server

    server = start_server(
        sqlite_url, tmp_path / "data", tmp_path / "uvicorn.log", PREFLAB_STUDY_JOINS_PER_MINUTE_PER_IP="2"
    )
    try:
        yield server
    finally:
        server.stop()


def test_new_participants_beyond_the_rate_limit_are_told_to_wait(limited_server, clip_files, browser, artifacts):
    server = limited_server
    s = seed(server, clip_files, [(0, 1)])
    study = create_study(server, s.admin, s.experiment_id)
    statuses = []
    for k in range(3):  # three people behind one address, each in a browser of their own
        context = browser.new_context()
        try:
            pg = context.new_page()
            statuses.append(pg.goto(f"{server.url}{study['path']}?PROLIFIC_PID=p{k}").status)
            if k == 2:
                assert pg.locator("#study-title").inner_text() == "Too many people are starting at once"
                assert "Please wait" in pg.locator("#study-message").inner_text()
                pg.screenshot(path=str(artifacts / "study-rate-limited.png"))
        finally:
            context.close()
    assert statuses == [200, 200, 429]
    assert [p.external_id for p, _ in participant_rows(server.database_url, study["id"])] == ["p0", "p1"]
    # Someone who already joined comes back without waiting.
    context = browser.new_context()
    try:
        assert context.new_page().goto(f"{server.url}{study['path']}?PROLIFIC_PID=p0").status == 200
    finally:
        context.close()
