"""Browser sessions: the cookie holds a random id; a ``browser_session`` row says who it is.

Signing in (``/t/<token>`` or the ``/login`` form) creates a row with the labeller, a
CSRF token, and its created / last-seen / expiry times, and sets the cookie
``preflab_session`` to a random id (``secrets.token_urlsafe(32)``). The database stores
only HMAC-SHA256(``PREFLAB_SECRET``, id): a copy of the database gives nobody a working
cookie, and changing the secret signs every browser out.

A session is honoured while all of these hold:

- its row exists: logout deletes it, and so do rotating the labeller's token and
  deactivating the labeller (``app.models``' flush hook);
- ``now < expires_at``: ``PREFLAB_SESSION_MAX_SECONDS`` after sign-in, and never later
  than the end of the token it was opened with;
- it was used within ``PREFLAB_SESSION_IDLE_SECONDS`` (``last_seen_at`` is written at most
  once a minute, or a tenth of the idle time if that is shorter);
- the labeller is active and their token has not expired.

Cookies are ``HttpOnly; SameSite=Lax; Path=/``, and ``Secure`` when
``Settings.secure_cookies`` is on, unless the request is plain HTTP to a loopback host
(the cookie is then scoped to that host and never crosses a network; browsers other than
Chrome and Firefox drop Secure cookies there). The session cookie's ``Max-Age`` is the
session's absolute lifetime; it is set once, at sign-in.

Before sign-in the only state is the login form's CSRF token: a random value in the
cookie ``preflab_csrf`` that the form must post back (double submit). Nothing is written
to the database for a visitor who has not signed in.

``WebSessionMiddleware`` gives each request a ``WebState`` (``scope["preflab.web"]``): the
session, looked up once on first use, and the ``Set-Cookie`` headers the handlers queued,
which it adds to whatever response goes out.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import ipaddress
import logging
import re
import secrets
from dataclasses import dataclass, field
from typing import TypeGuard

from sqlalchemy import delete, or_, select, update
from sqlalchemy.orm import Session
from starlette.datastructures import MutableHeaders
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.auth import token_expires_at
from app.db import Database
from app.models import BrowserSession, Labeller, utcnow
from app.settings import Settings

SESSION_COOKIE = "preflab_session"
CSRF_COOKIE = "preflab_csrf"
SCOPE_KEY = "preflab.web"
# What new ids look like; anything else in the cookie is not looked up at all.
_ID_SHAPE = re.compile(r"[A-Za-z0-9_-]{32,64}")
_TOUCH_EVERY = dt.timedelta(seconds=60)

log = logging.getLogger("preflab.websession")


@dataclass(frozen=True, slots=True)
class SignedIn:
    """An honoured session: its row id, the labeller, and the CSRF token its writes carry."""

    session_id: int
    labeller_id: int
    name: str
    role: str
    csrf: str

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"


@dataclass(slots=True)
class WebState:
    """Per request: the session (once looked up) and the cookies to set on the response."""

    looked_up: bool = False
    signed_in: SignedIn | None = None
    set_cookies: list[str] = field(default_factory=list)


def session_digest(secret: str, session_id: str) -> str:
    return hmac.new(secret.encode("utf-8"), session_id.encode("ascii"), hashlib.sha256).hexdigest()


def _plausible(value: str | None) -> TypeGuard[str]:
    return value is not None and _ID_SHAPE.fullmatch(value) is not None


# --- the database side ------------------------------------------------------------------

_BY_DIGEST = select(
    BrowserSession.id,
    BrowserSession.csrf,
    BrowserSession.last_seen_at,
    BrowserSession.expires_at,
    Labeller.id,
    Labeller.name,
    Labeller.role,
    Labeller.active,
    Labeller.token_issued_at,
).join(Labeller, Labeller.id == BrowserSession.labeller_id)


def lookup(database: Database, session_id: str | None, now: dt.datetime | None = None) -> tuple[SignedIn | None, bool]:
    """The session this cookie value opens, and whether its ``last_seen_at`` is due a write.

    One SELECT on the read engine (on SQLite it never waits for the write lock)."""
    if not _plausible(session_id):
        return None, False
    settings = database.settings
    now = now or utcnow()
    digest = session_digest(settings.secret, session_id)
    with database.read_engine.connect() as conn:
        row = conn.execute(_BY_DIGEST.where(BrowserSession.id_hash == digest)).first()
    if row is None:
        return None, False
    sid, csrf, last_seen, expires_at, labeller_id, name, role, active, issued_at = row
    idle = dt.timedelta(seconds=settings.session_idle_seconds)
    if not active or now >= expires_at or now >= last_seen + idle:
        return None, False
    token_end = token_expires_at(issued_at, settings)
    if token_end is not None and now >= token_end:
        return None, False
    due = now - last_seen >= min(_TOUCH_EVERY, idle / 10)
    return SignedIn(sid, labeller_id, name, role, csrf), due


def touch(database: Database, session_row_id: int, now: dt.datetime | None = None) -> None:
    """Record that the session was used now (what idle expiry counts from)."""
    with database.session() as s:
        s.execute(
            update(BrowserSession).where(BrowserSession.id == session_row_id).values(last_seen_at=now or utcnow())
        )


def create(
    session: Session, settings: Settings, labeller: Labeller, now: dt.datetime | None = None
) -> tuple[str, BrowserSession]:
    """A new session row for ``labeller``; returns (the cookie value, the row).

    Also deletes every expired session (sign-ins are rare; this keeps the table small)."""
    now = now or utcnow()
    idle = dt.timedelta(seconds=settings.session_idle_seconds)
    session.execute(
        delete(BrowserSession).where(or_(BrowserSession.expires_at <= now, BrowserSession.last_seen_at <= now - idle))
    )
    session_id = secrets.token_urlsafe(32)
    expires_at = now + dt.timedelta(seconds=settings.session_max_seconds)
    token_end = token_expires_at(labeller.token_issued_at, settings)
    if token_end is not None:
        expires_at = min(expires_at, token_end)
    row = BrowserSession(
        id_hash=session_digest(settings.secret, session_id),
        labeller_id=labeller.id,
        csrf=secrets.token_urlsafe(32),
        created_at=now,
        last_seen_at=now,
        expires_at=expires_at,
    )
    session.add(row)
    session.flush()
    return session_id, row


def end(database: Database, session_row_id: int) -> None:
    with database.session() as s:
        s.execute(delete(BrowserSession).where(BrowserSession.id == session_row_id))


# --- the request side -------------------------------------------------------------------


def _state(request: Request) -> WebState:
    state = request.scope.get(SCOPE_KEY)
    if state is None:  # a request that did not pass through the middleware
        state = request.scope[SCOPE_KEY] = WebState()
    return state


def _database(request: Request) -> Database:
    return request.app.state.database


def _loopback(host: str | None) -> bool:
    if not host:
        return False
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def cookie_is_secure(request: Request, settings: Settings) -> bool:
    """Whether this response's cookies get the Secure flag (see the module docstring)."""
    if not settings.secure_cookies:
        return False
    return not (request.url.scheme == "http" and _loopback(request.url.hostname))


def _cookie(request: Request, name: str, value: str, max_age: int | None) -> str:
    parts = [f"{name}={value}", "Path=/", "HttpOnly", "SameSite=Lax"]
    if max_age is not None:
        parts.append(f"Max-Age={max_age}")
    if cookie_is_secure(request, request.app.state.settings):
        parts.append("Secure")
    return "; ".join(parts)


def _queue(request: Request, header: str) -> None:
    _state(request).set_cookies.append(header)


def _resolve(request: Request, now: dt.datetime | None = None) -> tuple[SignedIn | None, bool]:
    state = _state(request)
    if state.looked_up:
        return state.signed_in, False
    signed_in, due = lookup(_database(request), request.cookies.get(SESSION_COOKIE), now)
    state.looked_up, state.signed_in = True, signed_in
    return signed_in, due


def current(request: Request) -> SignedIn | None:
    """The request's honoured session, or None (blocking: for sync routes)."""
    signed_in, due = _resolve(request)
    if due and signed_in is not None:
        touch(_database(request), signed_in.session_id)
    return signed_in


async def current_async(request: Request) -> SignedIn | None:
    """``current`` for async code: the touch (a write) runs in the thread pool, and on
    PostgreSQL the lookup too; on SQLite the lookup is a local read that WAL never blocks."""
    from starlette.concurrency import run_in_threadpool

    database = _database(request)
    if database.is_sqlite:
        signed_in, due = _resolve(request)
    else:
        signed_in, due = await run_in_threadpool(_resolve, request)
    if due and signed_in is not None:
        await run_in_threadpool(touch, database, signed_in.session_id)
    return signed_in


def sign_in(request: Request, labeller: Labeller) -> SignedIn:
    """End this browser's current session (if any) and start a new one for ``labeller``."""
    database, settings = _database(request), request.app.state.settings
    previous, _ = _resolve(request)
    with database.session() as s:
        if previous is not None:
            s.execute(delete(BrowserSession).where(BrowserSession.id == previous.session_id))
        session_id, row = create(s, settings, labeller)
        max_age = max(1, int((row.expires_at - row.created_at).total_seconds()))
        signed_in = SignedIn(row.id, labeller.id, labeller.name, labeller.role, row.csrf)
    if cookie_is_secure(request, settings) and request.url.scheme != "https":
        log.warning(
            "sign-in over plain HTTP at %s: the session cookie is Secure, so the browser will not keep it. "
            "Serve over HTTPS (behind a proxy: X-Forwarded-Proto and FORWARDED_ALLOW_IPS), or set "
            "PREFLAB_COOKIE_SECURE=0.",
            request.url.hostname,
        )
    _queue(request, _cookie(request, SESSION_COOKIE, session_id, max_age))
    state = _state(request)
    state.looked_up, state.signed_in = True, signed_in
    return signed_in


def sign_out(request: Request) -> None:
    """Delete this browser's session row (if any) and clear its cookie."""
    signed_in, _ = _resolve(request)
    if signed_in is not None:
        end(_database(request), signed_in.session_id)
    if SESSION_COOKIE in request.cookies or signed_in is not None:
        _queue(request, _cookie(request, SESSION_COOKIE, '""', 0))
    state = _state(request)
    state.looked_up, state.signed_in = True, None


def csrf_token(request: Request) -> str:
    """The CSRF token forms and API writes must send: the session's, or, before sign-in,
    the ``preflab_csrf`` cookie's (created on first use)."""
    signed_in, _ = _resolve(request)
    if signed_in is not None:
        return signed_in.csrf
    state = _state(request)
    value = request.cookies.get(CSRF_COOKIE)
    if not _plausible(value):
        queued = next((c for c in state.set_cookies if c.startswith(CSRF_COOKIE + "=")), None)
        if queued is not None:
            return queued.split(";", 1)[0].split("=", 1)[1]
        value = secrets.token_urlsafe(32)
        _queue(request, _cookie(request, CSRF_COOKIE, value, None))
    return value


def csrf_matches(request: Request, submitted: str | None) -> bool:
    """Whether ``submitted`` is this browser's current CSRF token (constant-time)."""
    if not submitted:
        return False
    signed_in, _ = _resolve(request)
    expected = signed_in.csrf if signed_in is not None else request.cookies.get(CSRF_COOKIE)
    return _plausible(expected) and hmac.compare_digest(submitted.encode(), expected.encode())


class WebSessionMiddleware:
    """Gives each HTTP request a ``WebState`` and adds the cookies it queued to the response."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = scope[SCOPE_KEY] = WebState()

        async def send_with_cookies(message: Message) -> None:
            if message["type"] == "http.response.start" and state.set_cookies:
                headers = MutableHeaders(scope=message)
                for header in state.set_cookies:
                    headers.append("set-cookie", header)
            await send(message)

        await self.app(scope, receive, send_with_cookies)
