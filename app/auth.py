"""Tokens and who is asking: bearer tokens for the API, a signed session cookie for pages.

Tokens are random (``secrets.token_urlsafe``), shown once, and stored as their SHA-256:
a leaked database does not leak working tokens. Lookup is by hash, and the final check
uses ``hmac.compare_digest`` so that timing says nothing about the token.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Labeller

SESSION_COOKIE = "preflab_session"


def new_token() -> str:
    return secrets.token_urlsafe(24)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def find_labeller_by_token(session: Session, token: str | None) -> Labeller | None:
    """The active labeller this token belongs to, or None."""
    if not token or len(token) > 200:
        return None
    digest = hash_token(token)
    labeller = session.scalar(select(Labeller).where(Labeller.token_hash == digest))
    if labeller is None or not labeller.active:
        return None
    if not hmac.compare_digest(labeller.token_hash, digest):
        return None
    return labeller


def create_labeller(session: Session, name: str, role: str = "labeller") -> tuple[Labeller, str]:
    """Create a labeller and return it with its token (the only time the token is known)."""
    token = new_token()
    labeller = Labeller(name=name, role=role, token_hash=hash_token(token))
    session.add(labeller)
    session.flush()
    return labeller, token


def rotate_token(session: Session, labeller: Labeller) -> str:
    token = new_token()
    labeller.token_hash = hash_token(token)
    session.flush()
    return token
