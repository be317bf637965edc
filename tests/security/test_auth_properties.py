"""Security properties: hashed tokens, constant-time comparison, cookie flags, CSRF, the secret."""

from __future__ import annotations

import hmac
import os
import subprocess
import sys
from pathlib import Path
from unittest import mock

import httpx
import pytest

from tests.app.api_support import add_labeller, bearer, seed
from tests.conftest import make_admin
from tests.security.support import form_csrf, meta_csrf, snapshot

ROOT = Path(__file__).resolve().parents[2]


def test_tokens_are_stored_only_as_hashes(tmp_path):
    """No raw token anywhere in the SQLite file (nor its WAL), only its SHA-256."""
    url = f"sqlite:///{tmp_path / 'preflab.db'}"
    from app.auth import hash_token
    from app.db import upgrade

    upgrade(url)
    tokens = [make_admin(url, "root"), add_labeller(url, "alice")[1], add_labeller(url, "bob")[1]]
    raw = b"".join(p.read_bytes() for p in tmp_path.iterdir() if p.name.startswith("preflab.db"))
    for token in tokens:
        assert token.encode() not in raw
        assert hash_token(token).encode() in raw  # the hash is what is stored (so the scan looked right)


def test_tokens_are_stored_only_as_hashes_on_postgresql(pg_url):
    from app.auth import hash_token
    from app.db import upgrade
    from tests.app.api_support import opened

    upgrade(pg_url)
    token = make_admin(pg_url)
    with opened(pg_url) as db, db.read_session() as s:
        from sqlalchemy import text

        dump = repr(s.execute(text("SELECT * FROM labeller")).all())
    assert token not in dump and hash_token(token) in dump


def test_token_comparison_goes_through_compare_digest(migrated_url, tmp_path):
    """Both token paths (API dependency and page sign-in) end in hmac.compare_digest."""
    from fastapi.testclient import TestClient

    from tests.app.api_support import client

    token = make_admin(migrated_url)
    real = hmac.compare_digest
    with client(migrated_url, tmp_path) as c:
        for module in ("app.api.deps", "app.auth"):
            with mock.patch(f"{module}.hmac.compare_digest", side_effect=real) as spy:
                if module == "app.api.deps":
                    assert c.get("/api/v1/me", headers=bearer(token)).status_code == 200
                else:
                    assert c.get(f"/t/{token}", follow_redirects=False).status_code == 303
            assert spy.called, module
        # And a digest mismatch at that final check is a refusal, not a pass.
        with mock.patch("app.api.deps.hmac.compare_digest", return_value=False):
            assert c.get("/api/v1/me", headers=bearer(token)).status_code == 401
    assert isinstance(c, TestClient)


def _set_cookie_headers(response: httpx.Response) -> list[str]:
    return [v for k, v in response.headers.multi_items() if k.lower() == "set-cookie"]


def test_session_cookies_are_httponly_and_samesite(live_server):
    url = live_server.database_url
    token = make_admin(url, "alice")
    with httpx.Client(base_url=live_server.url, follow_redirects=False, timeout=10) as c:
        r = c.get(f"/t/{token}")
        assert r.status_code == 303
        login_page = c.get("/login")
        r2 = c.post("/login", data={"name": "alice", "token": token, "csrf": form_csrf(login_page.text), "next": "/"})
        assert r2.status_code == 303
        for resp in (r, r2):
            cookies = [h for h in _set_cookie_headers(resp) if h.startswith("preflab_session=")]
            assert cookies, resp.headers
            for header in cookies:
                flags = {p.strip().split("=")[0].lower(): p.strip() for p in header.split(";")[1:]}
                assert "httponly" in flags, header
                assert flags.get("samesite", "").lower() in ("samesite=lax", "samesite=strict"), header
                assert "path" in flags


def test_form_posts_and_cookie_api_writes_need_the_csrf_token(live_server):
    url = live_server.database_url
    seeded = seed(url, 2)
    admin = make_admin(url, "alice")
    with httpx.Client(base_url=live_server.url, follow_redirects=False, timeout=10) as c:
        # /login without (or with a wrong) csrf field: 400, not signed in.
        c.get("/login")
        for data in ({"name": "alice", "token": admin}, {"name": "alice", "token": admin, "csrf": "forged" * 6}):
            r = c.post("/login", data=data)
            assert r.status_code == 400
            assert c.get("/api/v1/me").status_code == 401
        # A cross-site form POST carries no session cookie of ours and no csrf: still refused.
        with httpx.Client(base_url=live_server.url, follow_redirects=False, timeout=10) as evil:
            assert evil.post("/login", data={"name": "alice", "token": admin, "csrf": "x"}).status_code == 400

        assert c.get(f"/t/{admin}").status_code == 303
        csrf = meta_csrf(c.get(f"/label/{seeded.experiment_id}").text)
        before = snapshot(url)
        # Cookie-authenticated writes without X-CSRF-Token (or with a wrong one): 403, nothing changes.
        writes = [
            ("POST", "/api/v1/experiments", {"name": "csrf", "env_id": "Hopper-v5"}),
            ("PATCH", f"/api/v1/experiments/{seeded.experiment_id}", {"status": "done"}),
            ("POST", "/api/v1/labellers", {"name": "mallory", "role": "admin"}),
            ("POST", "/api/v1/labels", {"assignment_id": 1, "choice": "left"}),
            ("DELETE", "/api/v1/labels/1", None),
        ]
        for method, path, body in writes:
            for headers in ({}, {"X-CSRF-Token": ""}, {"X-CSRF-Token": csrf[:-1] + ("A" if csrf[-1] != "A" else "B")}):
                r = c.request(method, path, json=body, headers=headers)
                assert r.status_code == 403, (method, path, headers, r.status_code)
                assert "CSRF" in r.json()["detail"]
        assert snapshot(url) == before
        # With the token the same write works (so the refusals above were about CSRF).
        r = c.post("/api/v1/experiments", json={"name": "csrf", "env_id": "Hopper-v5"}, headers={"X-CSRF-Token": csrf})
        assert r.status_code == 201
        # /logout without the csrf field does not sign out; with it, it does.
        c.post("/logout", data={})
        assert c.get("/api/v1/me").status_code == 200
        c.post("/logout", data={"csrf": form_csrf(c.get("/login").text)})
        assert c.get("/api/v1/me").status_code == 401


def _serve(tmp_path: Path, **env: str) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith("PREFLAB_")}
    full.update(PREFLAB_DATA_DIR=str(tmp_path / "data"), PREFLAB_DATABASE_URL=f"sqlite:///{tmp_path / 'p.db'}", **env)
    cmd = [sys.executable, "-m", "preflab.cli", "serve", "--port", "0"]
    if (ROOT / ".venv" / "bin" / "preflab").exists():
        cmd = [str(ROOT / ".venv" / "bin" / "preflab"), "serve", "--port", "0"]
    return subprocess.run(cmd, env=full, cwd=tmp_path, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("secret", [None, "change-me-preflab-dev-secret"])
def test_serve_refuses_the_placeholder_secret_outside_dev_mode(tmp_path, secret):
    env = {} if secret is None else {"PREFLAB_SECRET": secret}
    proc = _serve(tmp_path, **env)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert "PREFLAB_SECRET" in out and "PREFLAB_DEV" in out, out
    assert "Traceback" not in out, out


def test_the_app_itself_refuses_the_placeholder_secret():
    """Also for `uvicorn --factory app.main:app_factory` run directly, bypassing the CLI."""
    from app.main import create_app
    from app.settings import PLACEHOLDER_SECRET, InsecureSettingsError, Settings

    with pytest.raises(InsecureSettingsError, match="PREFLAB_SECRET"):
        create_app(Settings(secret=PLACEHOLDER_SECRET, dev=False, database_url="sqlite://"))
    create_app(Settings(secret=PLACEHOLDER_SECRET, dev=True, database_url="sqlite://"))  # dev mode: allowed
