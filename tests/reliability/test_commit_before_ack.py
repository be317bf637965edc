"""A 2xx means the write is committed: the commit happens before the response starts.

Found while testing token revocation: FastAPI runs a yield-dependency's exit (our
commit) after the response is sent by default, so a rotated token still worked for the
next request, and a server killed in that gap lost a write it had acknowledged.
"""

from __future__ import annotations

import pytest
from sqlalchemy import event
from sqlalchemy.orm import Session

from tests.app.api_support import add_labeller, bearer, seed
from tests.conftest import make_admin


@pytest.fixture
def app_and_events(migrated_url, tmp_path):
    from app.db import Database
    from app.main import create_app
    from app.settings import Settings

    settings = Settings(database_url=migrated_url, data_dir=tmp_path, dev=True, secret="s")
    db = Database(settings, url=migrated_url)
    events: list[str] = []

    @event.listens_for(db.sessionmaker, "after_commit")
    def _committed(_session: Session) -> None:
        events.append("commit")

    app = create_app(settings, db)

    async def recording(scope, receive, send):  # type: ignore[no-untyped-def]
        async def send2(message):  # type: ignore[no-untyped-def]
            if message["type"] == "http.response.start":
                events.append(f"response {message['status']}")
            await send(message)

        await app(scope, receive, send2)

    yield recording, events, db
    db.dispose()


def test_every_write_route_commits_before_it_answers(app_and_events, migrated_url):
    from fastapi.testclient import TestClient

    recording, events, _db = app_and_events
    seeded = seed(migrated_url, 2)
    admin = make_admin(migrated_url)
    lab_id, lab = add_labeller(migrated_url, "lab")
    h = bearer(admin)
    calls = [
        ("POST", "/api/v1/experiments", {"name": "e2", "env_id": "Hopper-v5"}),
        ("PATCH", f"/api/v1/experiments/{seeded.experiment_id}", {"description": "changed"}),
        ("POST", "/api/v1/labellers", {"name": "bob"}),
        ("POST", f"/api/v1/labellers/{lab_id}/token", None),
        ("PATCH", f"/api/v1/labellers/{lab_id}", {"active": False}),
        ("POST", f"/api/v1/experiments/{seeded.experiment_id}/clips",
         {"clips": [{"key": "new", "video_path": "clips/new.mp4", "n_steps": 45, "fps": 30.0}]}),
        ("POST", f"/api/v1/experiments/{seeded.experiment_id}/comparisons",
         {"comparisons": [{"clip_a_id": seeded.clip_ids[0], "clip_b_id": seeded.clip_ids[3]}]}),
    ]
    with TestClient(recording) as c:
        for method, path, body in calls:
            events.clear()
            r = c.request(method, path, json=body, headers=h)
            assert 200 <= r.status_code < 300, (path, r.text)
            assert events and events[0] == "commit" and events[-1].startswith("response"), (method, path, events)
        # And so the revoked token is refused by the very next request.
        assert c.get("/api/v1/me", headers=bearer(lab)).status_code == 401
