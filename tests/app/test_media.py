"""/media serves clips from the data dir over real HTTP: Range, conditional requests,
and nothing outside the data dir (or outside the media allow-list) ever leaks."""

from __future__ import annotations

import http.client
import os
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from app.auth import create_labeller
from app.db import Database
from app.settings import Settings

# 10 000 bytes whose every slice is recognisable (not a multiple of the chunk size).
CLIP = bytes((i * 7 + i // 256) % 256 for i in range(10_000))


def add_labeller(database_url: str, name: str = "lab") -> str:
    db = Database(Settings(), url=database_url)
    try:
        with db.session() as s:
            _, token = create_labeller(s, name)
    finally:
        db.dispose()
    return token


def write_media(data_dir: Path) -> None:
    (data_dir / "clips").mkdir(parents=True, exist_ok=True)
    (data_dir / "clips" / "a.mp4").write_bytes(CLIP)
    (data_dir / "clips" / "with space.mp4").write_bytes(CLIP[:100])
    (data_dir / "clips" / "empty.mp4").write_bytes(b"")
    (data_dir / "segments").mkdir(exist_ok=True)
    (data_dir / "segments" / "a.npz").write_bytes(b"not for labellers")
    (data_dir / "preflab-secret.mp4.txt").write_text("nope")


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[object]:
    """One uvicorn on a SQLite file for the whole module (starting one costs ~1 s of CPU)."""
    from tests.conftest import start_server

    tmp = tmp_path_factory.mktemp("media")
    url = f"sqlite:///{tmp / 'preflab.db'}"
    srv = start_server(url, tmp / "data", tmp / "uvicorn.log")
    write_media(srv.data_dir)
    outside = tmp / "outside"
    outside.mkdir()
    (outside / "secret.mp4").write_bytes(b"secret outside the data dir")
    os.symlink(outside / "secret.mp4", srv.data_dir / "clips" / "escape.mp4")
    os.symlink(outside, srv.data_dir / "clips" / "outdir")
    os.symlink(srv.data_dir / "clips" / "a.mp4", srv.data_dir / "clips" / "alias.mp4")  # stays inside: fine
    os.symlink(srv.data_dir / "preflab.db", srv.data_dir / "clips" / "db.mp4")  # inside, but the database
    srv.token = add_labeller(url)  # type: ignore[attr-defined]
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def client(server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.token}"}, timeout=10) as c:
        yield c


def raw_get(server, raw_path: str, token: str | None) -> int:
    """Send ``raw_path`` byte for byte: httpx would normalise ``..`` away before sending."""
    parts = urlsplit(server.url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
    try:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        conn.request("GET", raw_path, headers=headers)
        resp = conn.getresponse()
        resp.read()
        return resp.status
    finally:
        conn.close()


def test_full_get_has_type_length_and_validators(client):
    r = client.get("/media/clips/a.mp4")
    assert r.status_code == 200
    assert r.content == CLIP
    assert r.headers["content-type"] == "video/mp4"
    assert r.headers["content-length"] == str(len(CLIP))
    assert r.headers["accept-ranges"] == "bytes"
    assert r.headers["etag"].startswith('"')
    assert r.headers["last-modified"].endswith("GMT")
    assert "private" in r.headers["cache-control"]

    head = client.head("/media/clips/a.mp4")
    assert head.status_code == 200
    assert head.content == b""
    assert head.headers["content-length"] == str(len(CLIP))
    assert head.headers["etag"] == r.headers["etag"]

    # The browser revalidates a cached clip instead of downloading it again.
    again = client.get("/media/clips/a.mp4", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    assert client.get("/media/clips/with%20space.mp4").content == CLIP[:100]


@pytest.mark.parametrize(
    ("header", "start", "end"),
    [
        ("bytes=0-99", 0, 99),
        ("bytes=100-199", 100, 199),
        ("bytes=9990-", 9990, 9999),  # open-ended
        ("bytes=-50", 9950, 9999),  # suffix: the last 50 bytes
        ("bytes=-20000", 0, 9999),  # a suffix longer than the file is the whole file
        ("bytes=9000-20000", 9000, 9999),  # an end past EOF is clipped
        ("bytes=0-0", 0, 0),
    ],
)
def test_single_range_is_206_with_exact_bytes(client, header, start, end):
    r = client.get("/media/clips/a.mp4", headers={"Range": header})
    assert r.status_code == 206
    assert r.headers["content-range"] == f"bytes {start}-{end}/{len(CLIP)}"
    assert r.headers["content-length"] == str(end - start + 1)
    assert r.headers["content-type"] == "video/mp4"
    assert r.content == CLIP[start : end + 1]


def test_head_with_range_gives_headers_only(client):
    r = client.head("/media/clips/a.mp4", headers={"Range": "bytes=10-19"})
    assert r.status_code == 206
    assert r.headers["content-range"] == f"bytes 10-19/{len(CLIP)}"
    assert r.headers["content-length"] == "10"
    assert r.content == b""


@pytest.mark.parametrize("header", ["bytes=10000-", "bytes=20000-20010", "bytes=-0", "bytes=50-10", "bytes=abc", "bytes=-"])
def test_unsatisfiable_or_malformed_range_is_416(client, header):
    r = client.get("/media/clips/a.mp4", headers={"Range": header})
    assert r.status_code == 416
    assert r.headers["content-range"] == f"bytes */{len(CLIP)}"


def test_empty_file_range_is_416_but_get_works(client):
    assert client.get("/media/clips/empty.mp4", headers={"Range": "bytes=0-"}).status_code == 416
    r = client.get("/media/clips/empty.mp4")
    assert r.status_code == 200 and r.content == b""


def test_ranges_the_server_may_ignore_get_the_whole_file(client, server):
    # Another unit, and multi-range (no browser asks that of a video): RFC 9110 lets us send 200.
    for header in ["items=0-5", "bytes=0-1,5-6"]:
        r = client.get("/media/clips/a.mp4", headers={"Range": header})
        assert r.status_code == 200 and r.content == CLIP, header
    # If-Range with a stale validator: the client's partial copy is of another version.
    r = client.get("/media/clips/a.mp4", headers={"Range": "bytes=0-9", "If-Range": '"stale"'})
    assert r.status_code == 200 and r.content == CLIP
    etag = client.head("/media/clips/a.mp4").headers["etag"]
    r = client.get("/media/clips/a.mp4", headers={"Range": "bytes=0-9", "If-Range": etag})
    assert r.status_code == 206 and r.content == CLIP[:10]


@pytest.mark.parametrize(
    "raw_path",
    [
        "/media/../preflab.db",
        "/media/clips/../../outside/secret.mp4",
        "/media/%2e%2e/%2e%2e/outside/secret.mp4",
        "/media/clips/%2e%2e/%2e%2e/outside/secret.mp4",
        "/media/clips/..%2f..%2foutside%2fsecret.mp4",
        "/media/%2Fetc%2Fpasswd",
        "/media//etc/passwd",
        "/media/clips/escape.mp4",  # symlink to a file outside the data dir
        "/media/clips/outdir/secret.mp4",  # through a symlinked directory outside
        "/media/clips/db.mp4",  # symlink inside the data dir, but to the database
        "/media/preflab.db",  # not a media file
        "/media/segments/a.npz",
        "/media/preflab-secret.mp4.txt",
        "/media/clips",  # a directory
        "/media/clips/",
        "/media/clips/missing.mp4",
        "/media/clips/a.mp4%00.txt",
        "/media/clips/..%5c..%5coutside%5csecret.mp4",
    ],
)
def test_nothing_outside_the_data_dir_or_the_allow_list(server, raw_path):
    assert raw_get(server, raw_path, server.token) == 404


def test_symlink_that_stays_inside_is_served(client):
    r = client.get("/media/clips/alias.mp4", headers={"Range": "bytes=0-9"})
    assert r.status_code == 206 and r.content == CLIP[:10]


def test_needs_a_signed_in_labeller(server):
    assert raw_get(server, "/media/clips/a.mp4", None) == 401
    assert raw_get(server, "/media/clips/a.mp4", "wrong-token") == 401
    # Probing paths without credentials says nothing about which files exist.
    assert raw_get(server, "/media/clips/missing.mp4", None) == 401
    r = httpx.get(server.url + "/media/clips/a.mp4", timeout=10)
    assert r.status_code == 401 and CLIP[:20] not in r.content


def test_range_and_auth_on_both_databases(live_server):
    """The same media route behind a labeller from SQLite and from PostgreSQL."""
    token = add_labeller(live_server.database_url)
    write_media(live_server.data_dir)
    with httpx.Client(base_url=live_server.url, timeout=10) as c:
        assert c.get("/media/clips/a.mp4").status_code == 401
        r = c.get("/media/clips/a.mp4", headers={"Authorization": f"Bearer {token}", "Range": "bytes=-10"})
        assert r.status_code == 206 and r.content == CLIP[-10:]


def test_the_clips_of_a_paused_or_finished_experiment_are_hidden_from_labellers(server, client):
    from app.models import Clip, Experiment
    from tests.conftest import make_admin

    (server.data_dir / "clips" / "held.mp4").write_bytes(CLIP[:500])
    db = Database(Settings(), url=server.database_url)
    try:
        with db.session() as s:
            exp = Experiment(name="held", env_id="Hopper-v5")
            s.add(exp)
            s.flush()
            s.add(Clip(experiment_id=exp.id, key="held-0", video_path="clips/held.mp4", n_steps=10, fps=30.0))
            exp_id = exp.id
        admin = {"Authorization": f"Bearer {make_admin(server.database_url, name='media-admin')}"}
        assert client.get("/media/clips/held.mp4").status_code == 200  # active: served
        for status in ("paused", "done"):
            with db.session() as s:
                s.get(Experiment, exp_id).status = status
            hidden = client.get("/media/clips/held.mp4")
            assert hidden.status_code == 404 and hidden.text == client.get("/media/clips/nothing.mp4").text, status
            assert client.head("/media/clips/held.mp4").status_code == 404
            assert httpx.get(server.url + "/media/clips/held.mp4", headers=admin).content == CLIP[:500]  # admins see it
        # A file that is no experiment's clip is judged by the path rules alone.
        assert client.get("/media/clips/a.mp4").status_code == 200
    finally:
        db.dispose()
