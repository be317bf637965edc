"""Route dependencies as type aliases, so route signatures read as plain data."""

from __future__ import annotations

import datetime as dt
import hmac
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from sqlalchemy import Engine, bindparam, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app import websession
from app.auth import hash_token, token_expires_at
from app.db import Database
from app.models import Labeller
from app.settings import Settings


# Trivial dependencies are async: FastAPI runs sync ones in the thread pool, and a
# thread hop per dependency is most of the cost of a small request.
async def get_database(request: Request) -> Database:
    return request.app.state.database


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_session(db: Annotated[Database, Depends(get_database)]) -> Iterator[Session]:
    """A read-write session, committed when the route returns without error."""
    with db.session() as session:
        yield session


def get_read_session(db: Annotated[Database, Depends(get_database)]) -> Iterator[Session]:
    """A read-only session (on SQLite it never takes the write lock)."""
    with db.read_session() as session:
        yield session


DatabaseDep = Annotated[Database, Depends(get_database)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
# scope="function": commit when the route returns, BEFORE the response is sent. FastAPI's
# default ("request") runs a yield-dependency's exit after the response went out, so a
# client could get 201 for a write whose commit then failed or never happened (server
# killed), and a rotated token kept working for the next request.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
ReadSessionDep = Annotated[Session, Depends(get_read_session)]


UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def _bearer(request: Request) -> str | None:
    """The token of an ``Authorization: Bearer`` header, if there is one."""
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return None


def _check_csrf(request: Request, signed_in: websession.SignedIn) -> None:
    """Cookie-authenticated writes must echo the session's CSRF token in X-CSRF-Token.

    A cross-site form can make the browser send the cookie but cannot read the token
    from our page, so it cannot forge the header. Bearer calls carry no ambient
    credential and need no such check.
    """
    sent = request.headers.get("x-csrf-token", "")
    if not hmac.compare_digest(signed_in.csrf.encode(), sent.encode()):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "Missing or wrong X-CSRF-Token header: cookie-signed-in writes must send the page's "
            "csrf-token (from <meta name=\"csrf-token\">), or use 'Authorization: Bearer <token>'.",
        )


_BY_HASH = select(
    Labeller.id, Labeller.name, Labeller.role, Labeller.active, Labeller.token_hash, Labeller.token_issued_at
).where(Labeller.token_hash == bindparam("digest"))


@lru_cache
def _by_hash_sql(engine: Engine) -> tuple[str, bool]:
    compiled = _BY_HASH.compile(dialect=engine.dialect)
    return compiled.string, compiled.positional


@dataclass(frozen=True, slots=True)
class Caller:
    """Who is asking: the active labeller a request's token belongs to (not an ORM row)."""

    id: int
    name: str
    role: str

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"


def _lookup(db: Database, token: str) -> Caller | None:
    """The active labeller holding ``token`` (the rule of app.auth.find_labeller_by_token).

    This runs on every request, so it is one precompiled SELECT on a pooled DBAPI
    connection: no ORM session, no transaction (a single SELECT is atomic on its own).
    """
    if len(token) > 200:
        return None
    digest = hash_token(token)
    sql, positional = _by_hash_sql(db.read_engine)
    raw = db.read_engine.raw_connection()
    try:
        cur = raw.cursor()
        cur.execute(sql, (digest,) if positional else {"digest": digest})
        row = cur.fetchone()
        cur.close()
    finally:
        raw.close()  # back to the pool (which rolls back anything left open)
    if row is None:
        return None
    id_, name, role, active, token_hash, issued_at = row
    if not active or not hmac.compare_digest(token_hash, digest):
        return None
    end = token_expires_at(_as_utc(issued_at), db.settings)
    if end is not None and dt.datetime.now(dt.UTC) >= end:
        return None
    return Caller(id=id_, name=name, role=role)


def _as_utc(value: dt.datetime | str) -> dt.datetime:
    """A timestamp as the DBAPI returns it (SQLite: ISO text; PostgreSQL: aware), in UTC."""
    if isinstance(value, str):
        value = dt.datetime.fromisoformat(value)
    return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


async def get_current_labeller(request: Request, db: DatabaseDep) -> Caller:
    """The caller of a bearer token, or else of the browser session cookie (whose writes
    must also carry the session's CSRF token)."""
    token = _bearer(request)
    if token is None and websession.SESSION_COOKIE in request.cookies:
        signed_in = await websession.current_async(request)
        if signed_in is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "Your session has ended (signed out, expired or revoked): sign in again at /login.",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if request.method in UNSAFE_METHODS:
            _check_csrf(request, signed_in)
        return Caller(id=signed_in.labeller_id, name=signed_in.name, role=signed_in.role)
    if not token:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "Missing credentials: send 'Authorization: Bearer <token>' or sign in at /login.",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if db.is_sqlite:
        # A read of one indexed row from a local file that WAL never blocks: cheaper done
        # here than the thread hop a sync dependency costs on every request.
        labeller = _lookup(db, token)
    else:
        labeller = await run_in_threadpool(_lookup, db, token)
    if labeller is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "Unknown, revoked or expired token.",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return labeller


CurrentLabeller = Annotated[Caller, Depends(get_current_labeller)]


async def get_admin(labeller: CurrentLabeller) -> Caller:
    if labeller.role != "admin":
        raise HTTPException(status.HTTP_403_FORBIDDEN, "This route needs an admin token.")
    return labeller


AdminUser = Annotated[Caller, Depends(get_admin)]
