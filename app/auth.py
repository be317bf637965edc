"""Tokens and who is asking: bearer tokens for the API and the sign-in links.

Tokens are random (``secrets.token_urlsafe``), shown once, and stored as their SHA-256:
a leaked database does not leak working tokens. Lookup is by hash, and the final check
uses ``hmac.compare_digest`` so that timing says nothing about the token.

A token works while its labeller is active and until ``PREFLAB_TOKEN_TTL_DAYS`` after it
was issued (``labeller.token_issued_at``; 0 days: no end). The same token is the API
bearer token and the ``/t/<token>`` sign-in link, so the link lasts exactly as long as the
token. Rotating a token or deactivating a labeller also ends their browser sessions
(``app.models``' flush hook; sessions themselves are ``app.websession``).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Labeller, utcnow
from app.settings import Settings, get_settings


def new_token() -> str:
    return secrets.token_urlsafe(24)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def token_expires_at(issued_at: dt.datetime, settings: Settings | None = None) -> dt.datetime | None:
    """When a token issued at ``issued_at`` stops working, or None if tokens never expire."""
    days = (settings or get_settings()).token_ttl_days
    return issued_at + dt.timedelta(days=days) if days > 0 else None


def token_expired(labeller: Labeller, settings: Settings | None = None, now: dt.datetime | None = None) -> bool:
    end = token_expires_at(labeller.token_issued_at, settings)
    return end is not None and (now or utcnow()) >= end


@dataclass(frozen=True, slots=True)
class TokenCheck:
    """The labeller a token belongs to, and why it cannot be used (None: it can)."""

    labeller: Labeller | None
    problem: str | None  # "unknown", "inactive", "expired" or None

    @property
    def ok(self) -> bool:
        return self.problem is None


def check_token(session: Session, token: str | None, settings: Settings | None = None) -> TokenCheck:
    """Look ``token`` up by hash and say whether it may sign in."""
    if not token or len(token) > 200:
        return TokenCheck(None, "unknown")
    digest = hash_token(token)
    labeller = session.scalar(select(Labeller).where(Labeller.token_hash == digest))
    if labeller is None or not hmac.compare_digest(labeller.token_hash, digest):
        return TokenCheck(None, "unknown")
    if not labeller.active:
        return TokenCheck(labeller, "inactive")
    if token_expired(labeller, settings):
        return TokenCheck(labeller, "expired")
    return TokenCheck(labeller, None)


def find_labeller_by_token(session: Session, token: str | None, settings: Settings | None = None) -> Labeller | None:
    """The active labeller this token belongs to (and has not expired), or None."""
    check = check_token(session, token, settings)
    return check.labeller if check.ok else None


def create_labeller(session: Session, name: str, role: str = "labeller") -> tuple[Labeller, str]:
    """Create a labeller and return it with its token (the only time the token is known)."""
    token = new_token()
    labeller = Labeller(name=name, role=role, token_hash=hash_token(token), token_issued_at=utcnow())
    session.add(labeller)
    session.flush()
    return labeller, token


def rotate_token(session: Session, labeller: Labeller) -> str:
    """Issue a new token (a fresh lifetime); the old one and every browser session end."""
    token = new_token()
    labeller.token_hash = hash_token(token)
    labeller.token_issued_at = utcnow()
    session.flush()
    return token
