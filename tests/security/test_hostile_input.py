"""Hostile input against a real uvicorn, on SQLite and PostgreSQL: every attempt gets the
right 4xx and changes nothing in the database (every table compared before and after)."""

from __future__ import annotations

import base64
import json

import httpx
import pytest
from itsdangerous import TimestampSigner

from tests.app.api_support import add_labeller, bearer, seed
from tests.conftest import make_admin
from tests.security.support import count, form_csrf, meta_csrf, raw_get, snapshot

XSS = '<script>alert("x")</script><img src=x onerror=alert(1)>'
SQLI = "x'); DROP TABLE label; --"


def _client(server) -> httpx.Client:
    return httpx.Client(base_url=server.url, timeout=15, follow_redirects=False)


@pytest.fixture
def world(live_server):
    """A seeded server: one experiment with 3 pairs, an admin and a labeller."""
    url = live_server.database_url
    seeded = seed(url, 3)
    admin = make_admin(url)
    lab_id, lab = add_labeller(url, "lab")
    return {"server": live_server, "url": url, "exp": seeded.experiment_id, "admin": admin, "lab": lab,
            "lab_id": lab_id, "seeded": seeded}


# --- numbers, bodies, content types ---------------------------------------------------


def test_out_of_range_numbers_are_422_not_500(world):
    """Found by the fuzzer: ids past 32/64 bits crashed the route (500) or cut the export stream."""
    before = snapshot(world["url"])
    with _client(world["server"]) as c:
        h = bearer(world["admin"])
        for big in (2**31, 2**63, 10**30):
            for method, path, body in (
                ("GET", f"/api/v1/experiments/{big}", None),
                ("PATCH", f"/api/v1/experiments/{big}", {"description": "x"}),
                ("GET", f"/api/v1/experiments/{big}/comparisons", None),
                ("POST", "/api/v1/labels", {"assignment_id": big, "choice": "left"}),
                ("PUT", f"/api/v1/labels/{big}", {"choice": "left"}),
                ("POST", f"/api/v1/labellers/{big}/token", None),
            ):
                r = c.request(method, path, json=body, headers=h)
                # 404 is right too where the backend can look the number up (SQLite to 2**63).
                assert r.status_code in (404, 422), (method, path, r.status_code, r.text)
                assert r.headers["content-type"].startswith("application/json")
            r = c.get(f"/api/v1/labels/export?experiment_id={big}", headers=h)
            assert r.status_code == 422, r.text  # refused before the stream starts
    assert snapshot(world["url"]) == before
    assert "Traceback" not in world["server"].log_path.read_text()


def test_oversized_malformed_and_wrongly_typed_bodies_change_nothing(world):
    url = world["url"]
    before = snapshot(url)
    good = {"name": "new-exp", "env_id": "Hopper-v5", "description": "d"}
    with _client(world["server"]) as c:
        h = bearer(world["admin"])
        big = {"name": "huge", "env_id": "Hopper-v5", "description": "x" * 2_000_000}
        assert c.post("/api/v1/experiments", json=big, headers=h).status_code == 413

        def chunks():
            yield b'{"name": "huge2", "env_id": "Hopper-v5", "description": "'
            for _ in range(40):
                yield b"y" * 50_000
            yield b'"}'

        r = c.post("/api/v1/experiments", content=chunks(), headers={**h, "content-type": "application/json"})
        assert r.status_code == 413
        cases = [
            (b"{not json", "application/json"),
            (json.dumps(good).encode(), "text/plain"),
            (b"name=new-exp&env_id=Hopper-v5", "application/x-www-form-urlencoded"),
            (json.dumps(good).encode(), "multipart/form-data; boundary=zzz"),
            (b"\xff\xfe\x00garbage", "application/json"),
            (json.dumps([good]).encode(), "application/json"),
            (json.dumps({**good, "config": "not-an-object"}).encode(), "application/json"),
            (json.dumps({**good, "name": ""}).encode(), "application/json"),
            (json.dumps({**good, "name": "a" * 10_000}).encode(), "application/json"),
            (b"", "application/json"),
        ]
        for body, ctype in cases:
            r = c.post("/api/v1/experiments", content=body, headers={**h, "content-type": ctype})
            assert 400 <= r.status_code < 500, (body[:40], ctype, r.status_code, r.text)
            assert r.headers["content-type"].startswith("application/json")
        # Labels: a wrong choice or wrong types never create a label.
        a = c.get(f"/api/v1/experiments/{world['exp']}/next", headers=bearer(world["lab"])).json()["assignment"]
        mid = snapshot(url)
        for body in ({"assignment_id": a["assignment_id"], "choice": "LEFT"},
                     {"assignment_id": str(a["assignment_id"]) + "x", "choice": "left"},
                     {"assignment_id": a["assignment_id"], "choice": "left", "response_ms": -5},
                     {"assignment_id": a["assignment_id"], "choice": ["left"]},
                     {"assignment_id": None, "choice": "left"}):
            r = c.post("/api/v1/labels", json=body, headers=bearer(world["lab"]))
            assert r.status_code == 422, (body, r.text)
        assert snapshot(url) == mid
    after = snapshot(url)
    # Only the labeller's lease (GET /next) is new; no experiment was created.
    assert after["experiment"] == before["experiment"]
    assert count(url, "label") == 0


# --- path traversal -------------------------------------------------------------------


def test_path_traversal_in_media_urls_and_clip_paths_is_refused(world, tmp_path):
    server = world["server"]
    data = server.data_dir
    secret = tmp_path / "secret.mp4"
    secret.write_bytes(b"SECRET-OUTSIDE-DATA-DIR")
    (data / "clips").mkdir(parents=True, exist_ok=True)
    (data / "clips" / "ok.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42-real-clip")
    (data / "checkpoint.pt").write_bytes(b"SECRET-CHECKPOINT")
    (data / ".hidden.mp4").write_bytes(b"SECRET-DOTFILE")
    (data / "clips" / "escape.mp4").symlink_to(secret)
    (data / "clips" / "db.mp4").symlink_to(data / "checkpoint.pt")
    h = {"Authorization": f"Bearer {world['lab']}"}
    status, body = raw_get(server.url, "/media/clips/ok.mp4", h)
    assert status == 200 and body.endswith(b"real-clip")
    attempts = [
        "/media/../secret.mp4",
        "/media/clips/../../secret.mp4",
        "/media/%2e%2e/secret.mp4",
        "/media/clips/%2e%2e%2f%2e%2e%2fsecret.mp4",
        "/media/..%2fsecret.mp4",
        "/media/%2F" + str(secret).lstrip("/").replace("/", "%2F"),
        "/media//" + str(secret).lstrip("/"),
        "/media/clips/..%5c..%5csecret.mp4",
        "/media/clips/ok.mp4%00.png",
        "/media/checkpoint.pt",
        "/media/preflab.db",
        "/media/.hidden.mp4",
        "/media/clips/escape.mp4",
        "/media/clips/db.mp4",
        "/media/clips/./ok.mp4/..",
    ]
    for path in attempts:
        status, body = raw_get(server.url, path, h)
        assert status in (400, 404), (path, status)
        assert b"SECRET" not in body and b"SQLite" not in body, path
    # Without credentials, even a real clip is refused.
    assert raw_get(server.url, "/media/clips/ok.mp4")[0] == 401

    before = snapshot(world["url"])
    with _client(server) as c:
        for bad in ("../secret.mp4", "/etc/passwd", "clips/../../x.mp4", "C:/x.mp4", "clips\\x.mp4", "a\x00.mp4"):
            clip = {"key": "k-" + bad, "video_path": bad, "n_steps": 45, "fps": 30.0}
            r = c.post(f"/api/v1/experiments/{world['exp']}/clips", json={"clips": [clip]}, headers=bearer(world["admin"]))
            assert r.status_code == 422, (bad, r.text)
    assert snapshot(world["url"]) == before


# --- SQL-looking strings --------------------------------------------------------------


def test_sql_looking_strings_are_stored_as_text(world):
    url = world["url"]
    labels_before = count(url, "label")
    with _client(world["server"]) as c:
        h = bearer(world["admin"])
        r = c.post("/api/v1/experiments", json={"name": SQLI, "env_id": "Hopper-v5", "description": "1; DELETE FROM experiment"},
                   headers=h)
        assert r.status_code == 201, r.text
        r = c.post("/api/v1/labellers", json={"name": "Robert'); DROP TABLE labeller;--"}, headers=h)
        assert r.status_code == 201, r.text
        names = [e["name"] for e in c.get("/api/v1/experiments", headers=h).json()["data"]]
        assert SQLI in names and "hopper" in names
        assert "Robert'); DROP TABLE labeller;--" in [x["name"] for x in c.get("/api/v1/labellers", headers=h).json()["data"]]
        for q in ("experiment_id=1 OR 1=1", "experiment_id=1;DROP TABLE label", "since=' OR ''='", "format=csv'--"):
            assert c.get(f"/api/v1/labels/export?{q}", headers=h).status_code == 422, q
        # A token that looks like SQL is just an unknown token.
        assert c.get("/api/v1/me", headers=bearer("' OR '1'='1")).status_code == 401
    assert count(url, "label") == labels_before and count(url, "labeller") == 3


# --- HTML/script escaping on every page -----------------------------------------------


def test_html_in_names_and_descriptions_is_escaped_on_every_page(live_server):
    url = live_server.database_url
    from app.auth import create_labeller
    from app.models import Experiment
    from tests.app.api_support import opened

    with opened(url) as db, db.session() as s:
        e1 = Experiment(name="evil" + XSS, env_id="Hopper-v5", description=XSS)
        e2 = Experiment(name="second" + XSS, env_id="Hopper-v5", description=XSS)
        s.add_all([e1, e2])
        _, admin = create_labeller(s, "admin" + XSS, role="admin")
        _, lab = create_labeller(s, "lab" + XSS)
        s.flush()
        ids = [e1.id, e2.id]
    pages_seen = 0
    for token, paths in ((lab, ["/", f"/label/{ids[0]}"]),
                         (admin, ["/", f"/label/{ids[0]}", "/experiments", f"/experiments/{ids[0]}/dashboard"])):
        with _client(live_server) as c:
            assert c.get(f"/t/{token}").status_code == 303
            for path in paths:
                r = c.get(path)
                assert r.status_code == 200, (path, r.status_code)
                html = r.text
                assert "<script>alert" not in html and "<img src=x" not in html, path
                assert "&lt;script&gt;alert" in html, f"{path} should show the text escaped"
                assert "script-src 'self'" in r.headers["content-security-policy"]
                pages_seen += 1
    # The login page echoes a wrong name back; it must be escaped too, and so must `next`.
    with _client(live_server) as c:
        page = c.get("/login", params={"next": '/"><script>alert(1)</script>'})
        assert "<script>alert" not in page.text
        r = c.post("/login", data={"name": XSS, "token": "nope", "csrf": form_csrf(page.text), "next": "/"})
        assert r.status_code == 401
        assert "<script>alert" not in r.text and "&lt;script&gt;" in r.text
    assert pages_seen == 6


# --- tokens and cookies ---------------------------------------------------------------


def test_replayed_forged_and_revoked_tokens_are_401_and_change_nothing(world):
    url, server = world["url"], world["server"]
    with _client(server) as c:
        h_admin = bearer(world["admin"])
        old = world["lab"]
        r = c.post(f"/api/v1/labellers/{world['lab_id']}/token", headers=h_admin)
        new = r.json()["token"]
        before = snapshot(url)
        forged = [old, old + "x", old[:-1], "", " ", "a" * 10_000, "\u00e9\u00e8" * 20, old.upper(),
                  base64.b64encode(b"admin").decode(), "null", "Bearer " + new]
        for tok in forged:
            for method, path, body in (("GET", "/api/v1/me", None),
                                       ("POST", "/api/v1/labels", {"assignment_id": 1, "choice": "left"}),
                                       ("POST", "/api/v1/experiments", {"name": "z", "env_id": "Hopper-v5"})):
                try:
                    r = c.request(method, path, json=body, headers={"Authorization": f"Bearer {tok}".encode()})
                except httpx.LocalProtocolError:  # not sendable as a header at all
                    continue
                assert r.status_code == 401, (forged.index(tok), tok[:20], path, r.status_code)
        for scheme in ("Basic " + base64.b64encode(b"lab:" + new.encode()).decode(), new, "Token " + new):
            assert c.get("/api/v1/me", headers={"Authorization": scheme}).status_code == 401
        # A sign-in link with an old or forged token signs nobody in.
        for tok in (old, "forged", "../../etc/passwd"):
            r = c.get(f"/t/{tok}")
            assert r.status_code in (401, 404)
            assert c.get("/api/v1/me").status_code == 401
        assert c.get("/api/v1/me", headers=bearer(new)).status_code == 200
        # A deactivated labeller's token stops at once.
        c.patch(f"/api/v1/labellers/{world['lab_id']}", json={"active": False}, headers=h_admin)
        assert c.get("/api/v1/me", headers=bearer(new)).status_code == 401
    after = snapshot(url)
    after["labeller"] = before["labeller"]  # only the deactivation we made ourselves
    assert after == before


def _session_cookie(server, token: str) -> str:
    with _client(server) as c:
        assert c.get(f"/t/{token}").status_code == 303
        return c.cookies["preflab_session"]


def test_tampered_and_forged_session_cookies_sign_nobody_in(world):
    server = world["server"]
    good = _session_cookie(server, world["admin"])
    assert world["admin"] not in good  # the cookie is a random id, not the token
    # A cookie in the old format (the token in a payload signed with the server's secret).
    old_format = TimestampSigner("test-secret-not-for-production").sign(
        base64.b64encode(json.dumps({"token": world["admin"], "csrf": "c" * 32}).encode())).decode()
    forged = [
        good[:-2] + ("AA" if not good.endswith("AA") else "BB"),  # one character changed
        good[:-1],
        good + "A",
        good.upper(),
        world["admin"],  # the token itself as the cookie
        world["lab"],
        old_format,
        "",
        "x" * 5000,
        "A" * 43,
    ]
    before = snapshot(world["url"])
    for cookie in forged:
        with httpx.Client(base_url=server.url, timeout=15, follow_redirects=False,
                          cookies={"preflab_session": cookie}) as c:
            assert c.get("/api/v1/me").status_code == 401, cookie[:30]
            assert c.get("/experiments").status_code == 303  # to /login
            r = c.post("/api/v1/experiments", json={"name": "forged", "env_id": "Hopper-v5"},
                       headers={"X-CSRF-Token": "c" * 32})
            assert r.status_code == 401
    with httpx.Client(base_url=server.url, timeout=15, cookies={"preflab_session": good}) as c:
        assert c.get("/api/v1/me").json()["role"] == "admin"  # the untampered one works
    assert snapshot(world["url"]) == before


# --- a labeller on every admin route --------------------------------------------------


def _admin_routes() -> list[tuple[str, str]]:
    """(method, path) of every route whose dependencies include the admin check."""
    from fastapi.routing import APIRoute

    from app.api.deps import get_admin
    from app.main import create_app
    from app.settings import Settings

    def needs_admin(dependant) -> bool:  # type: ignore[no-untyped-def]
        return dependant.call is get_admin or any(needs_admin(d) for d in dependant.dependencies)

    app = create_app(Settings(dev=True, secret="x", database_url="sqlite://"))
    try:  # FastAPI >= 0.16x keeps included routers nested in app.routes
        from fastapi.routing import iter_route_contexts

        flat = [(rc.original_route, rc.path, rc.methods) for rc in iter_route_contexts(app.routes)]
    except ImportError:
        flat = [(r, getattr(r, "path", None), getattr(r, "methods", None)) for r in app.routes]
    out = []
    for route, path, methods in flat:
        if isinstance(route, APIRoute) and needs_admin(route.dependant):
            for method in sorted(methods or route.methods):
                out.append((method, path))
    return sorted(set(out))


def test_a_labeller_token_or_cookie_on_every_admin_route_is_403(world):
    routes = _admin_routes()
    # Guards the enumeration itself: these are admin routes today.
    assert ("POST", "/api/v1/experiments") in routes and ("POST", "/api/v1/labellers") in routes
    assert ("GET", "/api/v1/labels/export") in routes and len(routes) >= 9
    url, server = world["url"], world["server"]
    ids = {"experiment_id": world["exp"], "labeller_id": world["lab_id"], "label_id": 1, "study_id": 1,
           "comparison_id": 1}
    bodies = {"POST": {"name": "zz", "env_id": "Hopper-v5", "clips": [], "comparisons": [], "quota": 1,
                       "completion_code": "X"},
              "PATCH": {"status": "done", "role": "admin", "active": True, "description": "pwned"}}
    before = snapshot(url)
    cookie = _session_cookie(server, world["lab"])
    with _client(server) as c, _client(server) as session:
        session.cookies.set("preflab_session", cookie)  # the labeller's browser session
        csrf = meta_csrf(session.get(f"/label/{world['exp']}").text)
        for method, path in routes:
            filled = path.format(**ids)
            body = bodies.get(method)
            r = c.request(method, filled, json=body, headers=bearer(world["lab"]))
            assert r.status_code == 403, (method, filled, r.status_code, r.text)
            r = session.request(method, filled, json=body, headers={"X-CSRF-Token": csrf})
            assert r.status_code == 403, ("cookie", method, filled, r.status_code)
            r = c.request(method, filled, json=body)
            assert r.status_code == 401, ("anonymous", method, filled)
        # The admin pages too.
        for path in ("/experiments", f"/experiments/{world['exp']}/dashboard"):
            assert session.get(path).status_code == 403
    assert snapshot(url) == before
