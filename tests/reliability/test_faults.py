"""Faults: the server SIGKILLed mid-burst, clip files missing or broken, the database gone for a while."""

from __future__ import annotations

import json
import random
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select

from app.models import Assignment, Comparison, Label
from tests.app.api_support import add_labeller, bearer, opened, seed
from tests.conftest import free_port, make_admin, start_server

CHOICES = ["left", "right", "equal", "cant_tell", "skip"]


def _consistency(url: str) -> tuple[dict[int, tuple[int, int, str]], list[str]]:
    """Every label by id, and what is wrong with the counters (empty when all hold)."""
    problems = []
    with opened(url) as db, db.read_session() as s:
        labels = {l.id: (l.comparison_id, l.labeller_id, l.choice) for l in s.scalars(select(Label))}
        counted = Counter(c for c, _, ch in labels.values() if ch != "skip")
        for comp in s.scalars(select(Comparison)):
            if comp.labels_done != counted.get(comp.id, 0):
                problems.append(f"comparison {comp.id}: labels_done={comp.labels_done}, labels={counted.get(comp.id, 0)}")
            if comp.needs_labels != (comp.labels_done < comp.labels_wanted):
                problems.append(f"comparison {comp.id}: needs_labels={comp.needs_labels} with {comp.labels_done}/{comp.labels_wanted}")
        have = {(c, who) for c, who, _ in labels.values()}
        for a in s.scalars(select(Assignment).where(Assignment.completed_at.is_not(None))):
            if (a.comparison_id, a.labeller_id) not in have:
                problems.append(f"assignment {a.id} completed without a label")
    return labels, problems


@pytest.mark.slow
def test_sigkill_during_a_burst_of_submissions_loses_no_acknowledged_label(db_url, tmp_path):
    """16 labellers submit as fast as they can; the server is SIGKILLed three times mid-burst."""
    data = tmp_path / "data"
    server = start_server(db_url, data, tmp_path / "uvicorn.log")
    seed(db_url, 400, labels_wanted=3)
    labellers = [add_labeller(db_url, f"lab{i}") for i in range(16)]
    acked: dict[int, tuple[int, int, str]] = {}  # label id -> (comparison, labeller, choice)
    lock = threading.Lock()
    errors: list[str] = []
    rounds, acked_per_round = 3, []

    for round_no in range(rounds):
        stop = threading.Event()
        base = server.url

        def work(lab_id: int, token: str, seed_: int) -> None:
            rng = random.Random(seed_)
            with httpx.Client(base_url=base, headers=bearer(token), timeout=10) as c:
                while not stop.is_set():
                    try:
                        a = c.get("/api/v1/experiments/1/next").json()["assignment"]
                        if a is None:
                            return
                        choice = rng.choice(CHOICES)
                        r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": choice})
                    except (httpx.TransportError, json.JSONDecodeError):
                        return  # the server died under us: this request is "not acknowledged"
                    if r.status_code in (200, 201):
                        body = r.json()
                        with lock:
                            acked[body["id"]] = (body["comparison_id"], lab_id, body["choice"])
                    elif r.status_code >= 500:
                        with lock:
                            errors.append(f"{r.status_code} {r.text[:200]}")

        threads = [threading.Thread(target=work, args=(i, t, 1000 * round_no + i)) for i, t in labellers]
        before = len(acked)
        for t in threads:
            t.start()
        # Kill once the burst is well under way: a fixed sleep gave a busy CI machine only
        # 20 labels. Wait for a number of acknowledged labels (varied by round), then a
        # little more so the kill lands mid-request rather than between bursts.
        deadline = time.monotonic() + 60
        while len(acked) - before < 40 + 20 * round_no and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.1 * round_no)
        server.process.kill()  # SIGKILL: no shutdown, no flush, mid-request
        server.process.wait()
        stop.set()
        for t in threads:
            t.join(30)
        acked_per_round.append(len(acked))
        server = start_server(db_url, data, tmp_path / "uvicorn.log")

    try:
        assert not errors, errors[:5]
        assert acked_per_round[0] > 20, "the burst was too small to mean anything"
        labels, problems = _consistency(db_url)
        assert not problems, problems[:10]
        for label_id, row in acked.items():
            assert labels.get(label_id) == row, f"acknowledged label {label_id} {row} is {labels.get(label_id)}"
        # The export after restart has each acknowledged label exactly once.
        with httpx.Client(base_url=server.url, headers=bearer(make_admin(db_url)), timeout=30) as c:
            rows = [json.loads(line) for line in c.get("/api/v1/labels/export?format=jsonl").text.splitlines()]
            ids = Counter(r["label_id"] for r in rows)
            assert all(n == 1 for n in ids.values())
            assert set(acked) <= set(ids)
            # And the restarted server goes on taking labels.
            lab_id, token = add_labeller(db_url, "after")
            a = c.get("/api/v1/experiments/1/next", headers=bearer(token)).json()["assignment"]
            assert c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"},
                          headers=bearer(token)).status_code == 201
    finally:
        server.stop()


# --- clip files -----------------------------------------------------------------------


def test_missing_or_broken_clip_files_are_a_clear_404_and_nothing_crashes(live_server):
    url, data = live_server.database_url, live_server.data_dir
    seeded = seed(url, 3)
    _, token = add_labeller(url, "lab")
    clips = data / "clips" / "hopper"
    clips.mkdir(parents=True)
    (clips / "c0.mp4").write_bytes(b"")  # empty (a render killed before it wrote anything)
    (clips / "c1.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 10)  # truncated
    (clips / "c2.mp4").mkdir()  # a directory where the file should be
    (clips / "c3.mp4").symlink_to(clips / "gone.mp4")  # a dangling link
    # c4, c5: missing entirely
    with httpx.Client(base_url=live_server.url, headers=bearer(token), timeout=10) as c:
        a = c.get(f"/api/v1/experiments/{seeded.experiment_id}/next").json()["assignment"]
        assert a is not None  # the API still hands out pairs whose files are broken
        r = c.get("/media/clips/hopper/c0.mp4")
        assert r.status_code == 200 and r.content == b"" and r.headers["content-length"] == "0"
        assert c.get("/media/clips/hopper/c0.mp4", headers={"Range": "bytes=0-10"}).status_code == 416
        r = c.get("/media/clips/hopper/c1.mp4")
        assert r.status_code == 200 and len(r.content) == 22  # served as is; the browser reports it
        for name in ("c2.mp4", "c3.mp4", "c4.mp4", "c5.mp4"):
            r = c.get(f"/media/clips/hopper/{name}")
            assert r.status_code == 404 and r.text == "No such clip.", name
            assert c.head(f"/media/clips/hopper/{name}").status_code == 404
        # A file removed while it is being streamed: the response ends, the server lives on.
        big = clips / "c4.mp4"
        big.write_bytes(b"\x01" * 3_000_000)
        with c.stream("GET", "/media/clips/hopper/c4.mp4") as r:
            chunks = r.iter_bytes()
            first = next(chunks)
            big.unlink()
            rest = b"".join(chunks)
        assert len(first) + len(rest) <= 3_000_000
        assert c.get("/healthz").status_code == 200
        assert c.get("/media/clips/hopper/c4.mp4").status_code == 404
    assert "Traceback" not in live_server.log_path.read_text()


# --- the database unreachable ---------------------------------------------------------


class Proxy:
    """A TCP forwarder to PostgreSQL that can be cut (all connections dropped, new ones refused) and restored."""

    def __init__(self, target_port: int) -> None:
        self.port = free_port()
        self.target = target_port
        self.conns: list[socket.socket] = []
        self.listener: socket.socket | None = None
        self.lock = threading.Lock()
        self.up()

    def up(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", self.port))
        threading.Thread(target=self._accept, args=(self.listener,), daemon=True).start()

    def down(self) -> None:
        assert self.listener is not None
        try:  # close() alone does not wake a thread blocked in accept() on Linux
            self.listener.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.listener.close()
        with self.lock:
            for s in self.conns:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
            self.conns.clear()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target))
            with self.lock:
                self.conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while chunk := src.recv(65536):
                dst.sendall(chunk)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.close()
                except OSError:
                    pass


@pytest.mark.postgres
def test_postgresql_briefly_unreachable_gives_503_then_recovers(pg_url, tmp_path):
    from app.db import upgrade

    upgrade(pg_url)
    seeded = seed(pg_url, 10)
    _, token = add_labeller(pg_url, "lab")
    pg_port = int(pg_url.split(":")[-1].split("/")[0])
    proxy = Proxy(pg_port)
    proxied = pg_url.replace(f":{pg_port}/", f":{proxy.port}/")
    server = start_server(proxied, tmp_path / "data", tmp_path / "uvicorn.log")
    try:
        with httpx.Client(base_url=server.url, headers=bearer(token), timeout=20) as c:
            a = c.get(f"/api/v1/experiments/{seeded.experiment_id}/next").json()["assignment"]
            proxy.down()
            t0 = time.monotonic()
            statuses = []
            for _ in range(3):
                r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"})
                statuses.append(r.status_code)
                assert r.status_code == 503, r.text
                assert r.headers.get("retry-after") and "nothing was changed" in r.json()["detail"]
                r = c.get(f"/api/v1/experiments/{seeded.experiment_id}/progress")
                assert r.status_code == 503, r.text
            assert time.monotonic() - t0 < 15, "answers must not hang while the database is away"
            assert c.get("/healthz").status_code == 200
            proxy.up()
            r = c.post("/api/v1/labels", json={"assignment_id": a["assignment_id"], "choice": "left"})
            assert r.status_code == 201, r.text
        labels, problems = _consistency(pg_url)
        assert not problems and len(labels) == 1
        assert "Traceback" not in Path(server.log_path).read_text()
    finally:
        server.stop()
        proxy.down()


@pytest.mark.postgres
def test_server_connections_killed_by_pg_terminate_backend_recover(pg_url, tmp_path):
    """An operator (or a failover) kills every server connection: the next requests succeed."""
    import psycopg

    from tests.conftest import PG_ADMIN_URL

    server = start_server(pg_url, tmp_path / "data", tmp_path / "uvicorn.log")
    try:
        seeded = seed(pg_url, 20)
        _, token = add_labeller(pg_url, "lab")
        dbname = pg_url.rsplit("/", 1)[1]
        with httpx.Client(base_url=server.url, headers=bearer(token), timeout=20) as c:
            done = 0
            for i in range(6):
                with psycopg.connect(PG_ADMIN_URL.replace("+psycopg", ""), autocommit=True) as admin:
                    admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                  "WHERE datname = %s AND pid <> pg_backend_pid()", (dbname,))
                a = c.get(f"/api/v1/experiments/{seeded.experiment_id}/next")
                assert a.status_code in (200, 503), a.text
                if a.status_code == 503:
                    a = c.get(f"/api/v1/experiments/{seeded.experiment_id}/next")
                assignment = a.json()["assignment"]
                r = c.post("/api/v1/labels", json={"assignment_id": assignment["assignment_id"], "choice": "right"})
                assert r.status_code in (201, 503), r.text
                if r.status_code == 201:
                    done += 1
            assert done >= 5
        labels, problems = _consistency(pg_url)
        assert not problems and len(labels) == done
        assert "Traceback" not in Path(server.log_path).read_text()
    finally:
        server.stop()
