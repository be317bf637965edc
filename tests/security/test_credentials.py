"""Credentials: no token in any log line; browser sessions are server-side records that
logout, token rotation, deactivation and expiry end; cookies Secure outside dev mode;
sign-in links expire with their token. Real uvicorn over HTTP on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select, text, update

from app.models import BrowserSession, Labeller
from preflab.serverproc import stop
from tests.app.api_support import add_labeller, bearer, opened, seed
from tests.conftest import LiveServer, free_port, make_admin, server_env, start_server
from tests.security.support import meta_csrf

ROOT = Path(__file__).resolve().parents[2]


def _browser(server: LiveServer, **kwargs) -> httpx.Client:  # type: ignore[no-untyped-def]
    return httpx.Client(base_url=server.url, timeout=15, follow_redirects=False, **kwargs)


@contextmanager
def _signed_in(server: LiveServer, token: str) -> Iterator[httpx.Client]:
    """A browser signed in through the token link."""
    with _browser(server) as c:
        assert c.get(f"/t/{token}").status_code == 303
        yield c


def _opens_pages(c: httpx.Client, experiment_id: int) -> bool:
    """Whether this browser is signed in: the labelling page opens and the API knows it."""
    me = c.get("/api/v1/me")  # first: the page clears a cookie that no longer opens anything
    page = c.get(f"/label/{experiment_id}")
    assert (page.status_code == 200) == (me.status_code == 200), (page.status_code, me.status_code)
    if page.status_code != 200:
        assert page.status_code == 303 and page.headers["location"].startswith("/login")
        assert me.status_code == 401
    return page.status_code == 200


def _set_cookies(response: httpx.Response) -> dict[str, str]:
    return {h.split("=", 1)[0]: h for k, h in response.headers.multi_items() if k.lower() == "set-cookie"}


def _backdate(url: str, **values: dt.datetime) -> None:
    with opened(url) as db, db.session() as s:
        s.execute(update(BrowserSession).values(**values))


# --- logs ------------------------------------------------------------------------------


@pytest.fixture
def serve_process(db_url, tmp_path) -> Iterator[tuple[str, Path, subprocess.Popen]]:
    """``preflab serve --workers 2`` as an operator runs it (log level info, outside dev
    mode), its stdout and stderr in one file."""
    from app.db import upgrade

    upgrade(db_url)
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFLAB_")}
    env.update(PREFLAB_DATABASE_URL=db_url, PREFLAB_DATA_DIR=str(tmp_path / "data"),
               PREFLAB_SECRET="a-long-random-secret-for-this-test-only")
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "preflab.cli", "serve", "--port", str(port), "--workers", "2"],
                                env=env, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, log_path.read_text()
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        yield base, log_path, proc
    finally:
        stop(proc)


def test_the_server_log_never_shows_a_token(db_url, serve_process):
    base, log_path, proc = serve_process
    seeded = seed(db_url, 1)
    admin = make_admin(db_url, "operator")
    _, lab = add_labeller(db_url, "lab")
    _, expired = add_labeller(db_url, "old")
    with opened(db_url) as db, db.session() as s:
        s.execute(update(Labeller).where(Labeller.name == "old")
                  .values(token_issued_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=400)))
    for _ in range(4):  # two server processes: each serves some of these
        with httpx.Client(base_url=base, timeout=15, follow_redirects=False) as c:
            assert c.get(f"/t/{expired}").status_code == 401
            assert c.get(f"/t/{lab}x").status_code == 401
            assert c.get(f"/t/{lab}").status_code == 303
            assert c.get(f"/t/{admin}", params={"next": f"/experiments/{seeded.experiment_id}/dashboard"}).status_code == 303
            assert c.get("/login", params={"token": lab, "next": "/"}).status_code == 200
            assert c.get("/api/v1/me", params={"access_token": admin}).status_code == 200  # by cookie
            assert c.get("/api/v1/me", headers=bearer(lab)).status_code == 200
    proc.terminate()
    proc.wait(15)
    log = log_path.read_text()
    for token in (lab, admin, expired, lab + "x"):
        assert token not in log
    # The access log was written, with the paths redacted rather than dropped.
    assert log.count('"GET /t/[redacted] HTTP/1.1" 303') == 4, log[-3000:]
    assert log.count('"GET /t/[redacted] HTTP/1.1" 401') == 8
    assert log.count('"GET /t/[redacted]?next=%2Fexperiments%2F') == 4
    assert "/login?token=[redacted]&next=" in log and "/api/v1/me?access_token=[redacted]" in log


def test_redaction_covers_every_logger_and_keeps_uvicorns_record_shape(caplog):
    import logging

    from app.logredact import install_log_redaction, redact

    install_log_redaction()
    install_log_redaction()  # idempotent
    secret = "AbC-123_xyz"
    assert redact(f"/t/{secret}?next=/label/1") == "/t/[redacted]?next=/label/1"
    assert redact(f"/root/t/{secret}") == "/root/t/[redacted]"
    assert redact(f"GET /x?a=1&token={secret}&b=2") == "GET /x?a=1&token=[redacted]&b=2"
    assert redact(f"Authorization: Bearer {secret}") == "Authorization: Bearer [redacted]"
    assert redact("/static/label.js?v=abc") == "/static/label.js?v=abc"
    with caplog.at_level(logging.INFO):
        logging.getLogger("uvicorn.access").info('%s - "%s %s HTTP/%s" %d', "127.0.0.1:1", "GET", f"/t/{secret}", "1.1", 303)
        logging.getLogger("preflab.anything").warning("link was %s", f"http://h/t/{secret}")
        try:
            raise ValueError(f"bad /t/{secret}")
        except ValueError:
            logging.getLogger("preflab.errors").exception("failed")
    access = caplog.records[0]
    assert len(access.args) == 5 and access.args[2] == "/t/[redacted]"
    assert secret not in caplog.text and "/t/[redacted]" in caplog.text
    assert all(secret not in (r.exc_text or "") for r in caplog.records)


# --- sessions are server-side records ------------------------------------------------


@pytest.fixture
def world(live_server):
    url = live_server.database_url
    seeded = seed(url, 2)
    admin = make_admin(url)
    lab_id, lab = add_labeller(url, "lab")
    return {"server": live_server, "url": url, "exp": seeded.experiment_id, "admin": admin, "lab": lab, "lab_id": lab_id}


def test_the_cookie_is_a_random_id_and_the_database_holds_only_its_keyed_hash(world):
    import hashlib
    import hmac

    with _signed_in(world["server"], world["lab"]) as c:
        cookie = c.cookies["preflab_session"]
        assert world["lab"] not in cookie and len(cookie) >= 40
    with opened(world["url"]) as db, db.read_session() as s:
        dump = repr(s.execute(text("SELECT * FROM browser_session")).all())
        row = s.scalar(select(BrowserSession))
    assert cookie not in dump and world["lab"] not in dump
    assert row.id_hash == hmac.new(b"test-secret-not-for-production", cookie.encode(), hashlib.sha256).hexdigest()
    assert row.labeller_id == world["lab_id"]
    assert row.created_at == row.last_seen_at and row.expires_at - row.created_at == dt.timedelta(days=7)


def test_after_logout_a_copy_of_the_old_cookie_opens_nothing(world):
    server, exp = world["server"], world["exp"]
    with _signed_in(server, world["lab"]) as c:
        assert _opens_pages(c, exp)
        copied = c.cookies["preflab_session"]
        csrf = meta_csrf(c.get(f"/label/{exp}").text)
        r = c.post("/logout", data={"csrf": csrf})
        assert r.status_code == 303 and r.headers["location"] == "/login"
        assert 'preflab_session=""' in _set_cookies(r)["preflab_session"]
        assert not _opens_pages(c, exp)
    with _browser(server, cookies={"preflab_session": copied}) as replay:
        r = replay.post("/api/v1/labels", json={"assignment_id": 1, "choice": "left"}, headers={"X-CSRF-Token": csrf})
        assert r.status_code == 401 and "session has ended" in r.json()["detail"]
        assert not _opens_pages(replay, exp)
    with opened(world["url"]) as db, db.read_session() as s:
        assert s.scalar(select(BrowserSession)) is None


def test_each_sign_in_is_its_own_session_with_its_own_csrf_token(world):
    server, exp = world["server"], world["exp"]
    with _signed_in(server, world["lab"]) as phone, _signed_in(server, world["lab"]) as laptop:
        assert phone.cookies["preflab_session"] != laptop.cookies["preflab_session"]
        phone_csrf = meta_csrf(phone.get(f"/label/{exp}").text)
        laptop_csrf = meta_csrf(laptop.get(f"/label/{exp}").text)
        assert phone_csrf != laptop_csrf
        a = laptop.get(f"/api/v1/experiments/{exp}/next").json()["assignment"]
        body = {"assignment_id": a["assignment_id"], "choice": "left"}
        assert laptop.post("/api/v1/labels", json=body, headers={"X-CSRF-Token": phone_csrf}).status_code == 403
        assert laptop.post("/api/v1/labels", json=body, headers={"X-CSRF-Token": laptop_csrf}).status_code == 201
        # Signing out on the laptop leaves the phone signed in.
        laptop.post("/logout", data={"csrf": laptop_csrf})
        assert not _opens_pages(laptop, exp) and _opens_pages(phone, exp)


@pytest.mark.parametrize("how", ["api", "cli"])
def test_rotating_a_token_signs_its_browsers_out(world, how):
    server, exp = world["server"], world["exp"]
    with _signed_in(server, world["lab"]) as c:
        assert _opens_pages(c, exp)
        if how == "api":
            r = httpx.post(f"{server.url}/api/v1/labellers/{world['lab_id']}/token", headers=bearer(world["admin"]))
            new = r.json()["token"]
        else:
            out = subprocess.run([sys.executable, "-m", "preflab.cli", "labeller", "rotate", "lab"], env=server.env(),
                                 cwd=ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
            new = re.search(r"token for lab: (\S+)", out).group(1)
        assert not _opens_pages(c, exp)
        assert c.get(f"/t/{world['lab']}").status_code == 401  # the old link too
        assert not _opens_pages(c, exp)
        assert c.get(f"/t/{new}").status_code == 303  # the new link signs in again
        assert _opens_pages(c, exp)


@pytest.mark.parametrize("how", ["api", "cli"])
def test_deactivating_a_labeller_signs_their_browsers_out_for_good(world, how):
    server, exp, lab_id = world["server"], world["exp"], world["lab_id"]
    admin = bearer(world["admin"])

    def set_active(active: bool) -> None:
        if how == "api":
            r = httpx.patch(f"{server.url}/api/v1/labellers/{lab_id}", json={"active": active}, headers=admin)
            assert r.status_code == 200
        else:
            subprocess.run([sys.executable, "-m", "preflab.cli", "labeller", "activate" if active else "deactivate", "lab"],
                           env=server.env(), cwd=ROOT, capture_output=True, timeout=60, check=True)

    with _signed_in(server, world["lab"]) as c:
        assert _opens_pages(c, exp)
        set_active(False)
        assert not _opens_pages(c, exp)
        assert c.get(f"/t/{world['lab']}").status_code == 401
        set_active(True)
        assert not _opens_pages(c, exp)  # reactivating does not bring the old session back
        assert c.get(f"/t/{world['lab']}").status_code == 303
        assert _opens_pages(c, exp)


def test_an_expired_session_is_refused(world):
    server, exp, url = world["server"], world["exp"], world["url"]
    now = dt.datetime.now(dt.timezone.utc)
    with _signed_in(server, world["lab"]) as c:
        assert _opens_pages(c, exp)
        _backdate(url, expires_at=now - dt.timedelta(seconds=1))  # past its absolute end
        assert not _opens_pages(c, exp)
    with _signed_in(server, world["lab"]) as c:
        _backdate(url, last_seen_at=now - dt.timedelta(hours=12, seconds=1))  # idle past the default 12 h
        assert not _opens_pages(c, exp)
    with _signed_in(server, world["lab"]) as c:
        _backdate(url, last_seen_at=now - dt.timedelta(hours=11))  # idle, but not for long enough
        assert _opens_pages(c, exp)
        with opened(url) as db, db.read_session() as s:  # and that use counted as activity
            assert s.scalar(select(BrowserSession.last_seen_at)) > now - dt.timedelta(minutes=1)


def test_session_lifetimes_follow_the_settings_in_real_time(db_url, tmp_path):
    """Idle 3 s, at most 10 s: a session in use outlives the idle limit, not the absolute one."""
    server = start_server(db_url, tmp_path / "data", tmp_path / "uvicorn.log",
                          PREFLAB_SESSION_IDLE_SECONDS="3", PREFLAB_SESSION_MAX_SECONDS="10")
    try:
        exp = seed(db_url, 1).experiment_id
        _, lab = add_labeller(db_url, "lab")
        with _browser(server) as c:
            r = c.get(f"/t/{lab}")
            signed_in_at = time.monotonic()
            assert "Max-Age=10" in _set_cookies(r)["preflab_session"]
            while time.monotonic() - signed_in_at < 4.5:  # used about every second
                time.sleep(1.0)
                assert _opens_pages(c, exp)
            time.sleep(3.5)  # then unused for longer than 3 s (and still before its 10 s end)
            assert time.monotonic() - signed_in_at < 10
            assert not _opens_pages(c, exp)
        with _browser(server) as c:
            assert c.get(f"/t/{lab}").status_code == 303
            signed_in_at = time.monotonic()
            cookie = c.cookies["preflab_session"]
        with _browser(server, cookies={"preflab_session": cookie}) as c:  # keeps it past its Max-Age
            while time.monotonic() - signed_in_at < 7:
                time.sleep(1.0)
                assert _opens_pages(c, exp)
            time.sleep(max(0.0, 10.5 - (time.monotonic() - signed_in_at)))  # in use, but 10 s are over
            assert not _opens_pages(c, exp)
    finally:
        server.stop()


# --- cookie flags --------------------------------------------------------------------


def test_cookies_are_secure_outside_dev_mode(migrated_url, tmp_path):
    server = start_server(migrated_url, tmp_path / "data", tmp_path / "uvicorn.log", PREFLAB_DEV="0")
    try:
        exp = seed(migrated_url, 1).experiment_id
        _, lab = add_labeller(migrated_url, "lab")

        def flags(header: str) -> set[str]:
            return {p.strip().split("=")[0].lower() for p in header.split(";")[1:]}

        # Served under a real name (as through a proxy) and over HTTPS (X-Forwarded-Proto from
        # a proxy on this host, which uvicorn trusts): both cookies are Secure.
        for headers in ({"Host": "labels.example.org"}, {"X-Forwarded-Proto": "https"}):
            with _browser(server, headers=headers) as c:
                form = _set_cookies(c.get("/login"))["preflab_csrf"]
                session = _set_cookies(c.get(f"/t/{lab}"))["preflab_session"]
                for header in (form, session):
                    assert {"secure", "httponly", "samesite", "path"} <= flags(header), header
                    assert "samesite=lax" in header.lower()
        # Plain HTTP to a loopback address (`preflab up`): no Secure, or some browsers would
        # drop the cookie; it is scoped to this host and never crosses a network.
        with _browser(server) as c:
            session = _set_cookies(c.get(f"/t/{lab}"))["preflab_session"]
            assert "secure" not in flags(session) and "httponly" in flags(session)
            assert _opens_pages(c, exp)
    finally:
        server.stop()


def test_the_secure_setting_wins_over_the_mode(migrated_url, tmp_path):
    from fastapi.testclient import TestClient

    from app.db import Database
    from app.main import create_app
    from app.settings import Settings

    _, lab = add_labeller(migrated_url, "lab")
    cases = [({"dev": True}, False), ({"dev": False}, True), ({"dev": True, "cookie_secure": True}, True),
             ({"dev": False, "cookie_secure": False}, False)]
    for overrides, secure in cases:
        s = Settings(database_url=migrated_url, data_dir=tmp_path, secret="s" * 40, **overrides)  # type: ignore[arg-type]
        with TestClient(create_app(s, Database(s, url=migrated_url)), base_url="http://labels.example.org") as c:
            header = _set_cookies(c.get(f"/t/{lab}", follow_redirects=False))["preflab_session"]
            assert ("Secure" in header) is secure, (overrides, header)


# --- sign-in links expire with their token --------------------------------------------


def test_sign_in_links_expire_with_their_token_and_rotation_issues_a_fresh_one(world):
    server, exp, url = world["server"], world["exp"], world["url"]
    with _signed_in(server, world["lab"]) as c:
        assert _opens_pages(c, exp)
        with opened(url) as db, db.session() as s:  # the token was issued 30 days ago
            s.execute(update(Labeller).where(Labeller.id == world["lab_id"])
                      .values(token_issued_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=30, seconds=1)))
        assert not _opens_pages(c, exp)  # the session it opened ends with it
        r = c.get(f"/t/{world['lab']}")
        assert r.status_code == 401 and "has expired" in r.text and "Ask the operator" in r.text
        form = c.get("/login")
        r = c.post("/login", data={"name": "lab", "token": world["lab"], "csrf": re.search(
            r'name="csrf" value="([^"]+)"', form.text).group(1)})
        assert r.status_code == 401 and "expired" in r.text
        r = c.get("/api/v1/me", headers=bearer(world["lab"]))
        assert r.status_code == 401 and "expired" in r.json()["detail"]
        new = httpx.post(f"{server.url}/api/v1/labellers/{world['lab_id']}/token", headers=bearer(world["admin"])).json()["token"]
        assert c.get(f"/t/{new}").status_code == 303 and _opens_pages(c, exp)
    # A session opened 29 days into its token's life ends with the token, a day later.
    issued = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=29)
    with opened(url) as db, db.session() as s:
        s.execute(update(Labeller).where(Labeller.id == world["lab_id"]).values(token_issued_at=issued))
    with _signed_in(server, new) as c:
        assert _opens_pages(c, exp)
    with opened(url) as db, db.read_session() as s:
        ends = s.scalars(select(BrowserSession.expires_at)).all()
    assert issued + dt.timedelta(days=30) in ends


def test_a_zero_token_lifetime_means_tokens_never_expire(migrated_url):
    from app.auth import check_token
    from app.settings import Settings

    _, lab = add_labeller(migrated_url, "lab")
    with opened(migrated_url) as db, db.session() as s:
        s.execute(update(Labeller).values(token_issued_at=dt.datetime(2000, 1, 1, tzinfo=dt.timezone.utc)))
    with opened(migrated_url) as db, db.read_session() as s:
        assert check_token(s, lab, Settings(token_ttl_days=30)).problem == "expired"
        assert check_token(s, lab, Settings(token_ttl_days=0)).ok


def test_preflab_up_replaces_an_expired_token_it_kept(migrated_url, tmp_path):
    """`preflab up` keeps its tokens in tokens.json; an expired one is rotated, not printed dead."""
    from app.auth import find_labeller_by_token
    from preflab.commands.up import _tokens

    names = [("operator", "admin"), ("labeller", "labeller")]
    with opened(migrated_url) as db:
        first = _tokens(db, tmp_path, names)
        assert _tokens(db, tmp_path, names) == first  # kept while valid
        with db.session() as s:
            s.execute(update(Labeller).where(Labeller.name == "labeller")
                      .values(token_issued_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=31)))
        second = _tokens(db, tmp_path, names)
        assert second["operator"] == first["operator"] and second["labeller"] != first["labeller"]
        with db.read_session() as s:
            assert find_labeller_by_token(s, second["labeller"]) is not None
