"""Sign-in, sign-out and the page shells over real HTTP (uvicorn + httpx with cookies)."""

from __future__ import annotations

import re
from collections.abc import Iterator

import httpx
import pytest

from app.auth import create_labeller, rotate_token
from app.db import Database
from app.models import Experiment, Labeller
from app.settings import Settings

EVIL_DESCRIPTION = '<script>alert("desc")</script> Hop forward & "fast"\nsecond line'
EVIL_NAME = "<img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Iterator[dict]:
    from tests.conftest import start_server

    tmp = tmp_path_factory.mktemp("pages")
    url = f"sqlite:///{tmp / 'preflab.db'}"
    srv = start_server(url, tmp / "data", tmp / "uvicorn.log")
    db = Database(Settings(), url=url)
    with db.session() as s:
        hop = Experiment(name="hopper-speed", env_id="Hopper-v5", description=EVIL_DESCRIPTION)
        other = Experiment(name="<b>humanoid</b>", env_id="Humanoid-v5", description="stand up")
        paused = Experiment(name="paused-one", env_id="Hopper-v5", status="paused")
        s.add_all([hop, other, paused])
        _, token = create_labeller(s, "alice")
        _, evil_token = create_labeller(s, EVIL_NAME)
        s.flush()
        ids = {"hop": hop.id, "other": other.id, "paused": paused.id}
    try:
        yield {"server": srv, "url": srv.url, "token": token, "evil_token": evil_token, "ids": ids, "db": db}
    finally:
        db.dispose()
        srv.stop()


@pytest.fixture
def browser(site) -> Iterator[httpx.Client]:
    """A cookie-keeping client that does not follow redirects (we check where they go)."""
    with httpx.Client(base_url=site["url"], timeout=10, follow_redirects=False) as c:
        yield c


def csrf_of(html: str) -> str:
    m = re.search(r'name="csrf" value="([^"]+)"', html)
    assert m, "no CSRF field in the form"
    return m.group(1)


def meta_csrf(html: str) -> str:
    m = re.search(r'<meta name="csrf-token" content="([^"]+)">', html)
    assert m, "no csrf-token meta"
    return m.group(1)


def sign_in_with_form(c: httpx.Client, name: str, token: str, next_: str = "/") -> httpx.Response:
    form = c.get("/login")
    return c.post("/login", data={"name": name, "token": token, "csrf": csrf_of(form.text), "next": next_})


def test_login_form_signs_in_with_csrf_and_a_safe_cookie(site, browser):
    form = browser.get("/login")
    assert form.status_code == 200
    assert 'name="token"' in form.text and 'type="password"' in form.text
    pre_login_csrf = csrf_of(form.text)

    r = browser.post("/login", data={"name": "Alice", "token": site["token"], "csrf": pre_login_csrf})
    assert r.status_code == 303 and r.headers["location"] == "/"
    cookie = r.headers["set-cookie"].lower()
    assert "preflab_session=" in cookie and "httponly" in cookie and "samesite=lax" in cookie

    # Two active experiments: a list, each a link to its labelling page; the paused one is hidden.
    home = browser.get("/")
    assert home.status_code == 200
    assert f'href="/label/{site["ids"]["hop"]}"' in home.text
    assert f'href="/label/{site["ids"]["other"]}"' in home.text
    assert "paused-one" not in home.text
    # Signing in starts a new session with a new CSRF token.
    assert meta_csrf(home.text) != pre_login_csrf

    page = browser.get(f"/label/{site['ids']['hop']}")
    assert page.status_code == 200
    assert 'data-experiment-id="%d"' % site["ids"]["hop"] in page.text
    assert meta_csrf(page.text) == meta_csrf(home.text)
    for label in ["Left is better", "Right is better", "Equal", "Can't tell", "Skip", "Undo", "Replay"]:
        assert label in page.text, label
    assert page.headers["cache-control"] == "no-store"
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_login_without_the_csrf_field_is_refused(site, browser):
    browser.get("/login")
    r = browser.post("/login", data={"name": "alice", "token": site["token"], "csrf": "forged"})
    assert r.status_code == 400
    assert "form expired" in r.text
    assert browser.get("/").status_code == 303  # still signed out


@pytest.mark.parametrize(("name", "which"), [("alice", "wrong"), ("bob", "right"), ("", "right")])
def test_wrong_name_or_token_shows_an_error(site, browser, name, which):
    token = site["token"] if which == "right" else "not-a-token"
    r = sign_in_with_form(browser, name, token)
    assert r.status_code == 401
    assert 'role="alert"' in r.text and "do not match an active labeller" in r.text
    assert site["token"] not in r.text  # the token is never echoed back
    assert f'value="{name}"' in r.text  # the name is kept for a second try
    assert browser.get("/").headers["location"] == "/login?next=/"


def test_token_link_signs_in_and_drops_the_token_from_the_address(site, browser):
    r = browser.get(f"/t/{site['token']}")
    assert r.status_code == 303 and r.headers["location"] == "/"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert browser.get("/").status_code == 200

    with httpx.Client(base_url=site["url"], timeout=10, follow_redirects=False) as other:
        bad = other.get("/t/this-is-not-a-token")
        assert bad.status_code == 401
        assert "not valid" in bad.text
        assert other.get("/").status_code == 303


def test_redirects_back_after_sign_in_but_never_off_site(site, browser):
    label_url = f"/label/{site['ids']['hop']}"
    r = browser.get(label_url)
    assert r.status_code == 303 and r.headers["location"] == f"/login?next={label_url}"
    form = browser.get(r.headers["location"])
    assert f'name="next" value="{label_url}"' in form.text
    r = browser.post("/login", data={"name": "alice", "token": site["token"], "csrf": csrf_of(form.text), "next": label_url})
    assert r.headers["location"] == label_url
    for evil in ["//evil.example/x", "https://evil.example/", "/\\evil.example"]:
        assert browser.get(f"/t/{site['token']}", params={"next": evil}).headers["location"] == "/"


def test_user_text_is_escaped_everywhere(site, browser):
    browser.get(f"/t/{site['evil_token']}")
    home = browser.get("/")
    page = browser.get(f"/label/{site['ids']['hop']}")
    for html in (home.text, page.text):
        assert "<script>alert" not in html
        assert "<img src=x" not in html
        assert "&lt;img src=x onerror=alert(1)&gt;" in html  # the labeller's name, as text
    assert "&lt;script&gt;alert(&#34;desc&#34;)&lt;/script&gt; Hop forward &amp; &#34;fast&#34;" in page.text
    assert "<b>humanoid</b>" not in home.text and "&lt;b&gt;humanoid&lt;/b&gt;" in home.text
    # The only scripts on the page are our own files.
    assert re.findall(r"<script[^>]*>", page.text) == [re.search(r'<script type="module" src="/static/label\.js\?v=[0-9a-f]+">', page.text).group(0)]


def test_logout_needs_the_csrf_token_then_ends_the_session(site, browser):
    browser.get(f"/t/{site['token']}")
    home = browser.get("/")
    assert browser.post("/logout", data={"csrf": "forged"}).status_code == 303
    assert browser.get("/").status_code == 200  # a forged logout did nothing
    r = browser.post("/logout", data={"csrf": meta_csrf(home.text)})
    assert r.status_code == 303 and r.headers["location"] == "/login"
    assert browser.get("/").status_code == 303
    assert browser.get(f"/label/{site['ids']['hop']}").headers["location"].startswith("/login")


def test_unknown_or_paused_experiment_is_404_for_labellers(site, browser):
    browser.get(f"/t/{site['token']}")
    assert browser.get("/label/999999").status_code == 404
    r = browser.get(f"/label/{site['ids']['paused']}")
    assert r.status_code == 404 and "not taking labels" in r.text


def test_a_rotated_token_ends_the_page_session(site):
    db: Database = site["db"]
    with db.session() as s:
        labeller, token = create_labeller(s, "carol")
    with httpx.Client(base_url=site["url"], timeout=10, follow_redirects=False) as c:
        c.get(f"/t/{token}")
        assert c.get("/").status_code == 200
        with db.session() as s:
            rotate_token(s, s.get(Labeller, labeller.id))
        assert c.get("/").status_code == 303


def test_only_active_experiment_redirects_straight_to_its_page(tmp_path):
    from tests.conftest import start_server

    url = f"sqlite:///{tmp_path / 'one.db'}"
    srv = start_server(url, tmp_path / "data", tmp_path / "uvicorn.log")
    try:
        db = Database(Settings(), url=url)
        with db.session() as s:
            exp = Experiment(name="only", env_id="Hopper-v5", description="hop")
            s.add(exp)
            _, token = create_labeller(s, "dave")
            s.flush()
            exp_id = exp.id
        db.dispose()
        with httpx.Client(base_url=srv.url, timeout=10, follow_redirects=False) as c:
            c.get(f"/t/{token}")
            r = c.get("/")
            assert r.status_code == 303 and r.headers["location"] == f"/label/{exp_id}"
    finally:
        srv.stop()
