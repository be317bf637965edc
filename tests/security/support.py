"""Helpers for the security and reliability tests: snapshots of every table, raw HTTP, seeding."""

from __future__ import annotations

import http.client
import re
from urllib.parse import urlsplit

from sqlalchemy import select, text

from app.db import Database
from app.models import Base
from app.settings import Settings


# Who is signed in, not data a request could corrupt: the tests' own sign-ins add rows.
NOT_SNAPSHOTTED = frozenset({"browser_session"})


def snapshot(url: str) -> dict[str, list[tuple]]:
    """Every row of every table (but NOT_SNAPSHOTTED), sorted: equal snapshots mean nothing changed."""
    db = Database(Settings(), url=url)
    try:
        with db.read_session() as s:
            out = {}
            for table in Base.metadata.sorted_tables:
                if table.name in NOT_SNAPSHOTTED:
                    continue
                rows = s.execute(select(table)).all()
                out[table.name] = sorted((tuple(map(repr, r)) for r in rows))
            return out
    finally:
        db.dispose()


def count(url: str, table: str) -> int:
    db = Database(Settings(), url=url)
    try:
        with db.read_session() as s:
            return int(s.scalar(text(f"SELECT count(*) FROM {table}")))
    finally:
        db.dispose()


def raw_get(base_url: str, raw_path: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    """GET exactly ``raw_path`` (no client-side normalising of ``..`` or ``%2e``)."""
    parts = urlsplit(base_url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
    try:
        conn.request("GET", raw_path, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


def form_csrf(html: str) -> str:
    m = re.search(r'name="csrf" value="([^"]+)"', html)
    assert m, "no CSRF field in the form"
    return m.group(1)


def meta_csrf(html: str) -> str:
    m = re.search(r'<meta name="csrf-token" content="([^"]+)">', html)
    assert m, "no csrf-token meta"
    return m.group(1)
