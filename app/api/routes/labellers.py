"""Labellers and their tokens (admin only). Tokens are shown once and stored hashed."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.api.deps import AdminUser, ReadSessionDep, SessionDep
from app.api.schemas import LabellerCreate, LabellerPublic, LabellersPublic, LabellerUpdate, LabellerWithToken
from app.auth import create_labeller, rotate_token
from app.models import Labeller

router = APIRouter(prefix="/labellers", tags=["labellers"])


def _get(session: Session, labeller_id: int) -> Labeller:
    labeller = session.get(Labeller, labeller_id)
    if labeller is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"No labeller {labeller_id}; list them with GET /api/v1/labellers."
        )
    return labeller


def _with_token(labeller: Labeller, token: str) -> LabellerWithToken:
    return LabellerWithToken(**LabellerPublic.model_validate(labeller).model_dump(), token=token)


@router.post("", status_code=status.HTTP_201_CREATED)
def add_labeller(body: LabellerCreate, _admin: AdminUser, session: SessionDep) -> LabellerWithToken:
    """Create a labeller and return its token (shown only this once)."""
    if session.scalar(select(func.count()).where(Labeller.name == body.name)):
        raise HTTPException(status.HTTP_409_CONFLICT, f"A labeller named {body.name!r} exists; pick another name.")
    labeller, token = create_labeller(session, body.name, role=body.role)
    return _with_token(labeller, token)


@router.get("")
def list_labellers(_admin: AdminUser, session: ReadSessionDep) -> LabellersPublic:
    """All labellers (no tokens: only their hashes are stored)."""
    rows = session.scalars(select(Labeller).order_by(Labeller.id)).all()
    return LabellersPublic(data=[LabellerPublic.model_validate(r) for r in rows], count=len(rows))


@router.post("/{labeller_id}/token")
def rotate_labeller_token(labeller_id: int, _admin: AdminUser, session: SessionDep) -> LabellerWithToken:
    """Issue a new token; the old one stops working at once."""
    labeller = _get(session, labeller_id)
    token = rotate_token(session, labeller)
    return _with_token(labeller, token)


@router.patch("/{labeller_id}")
def update_labeller(labeller_id: int, body: LabellerUpdate, admin: AdminUser, session: SessionDep) -> LabellerPublic:
    """Deactivate/reactivate a labeller or change their role."""
    labeller = _get(session, labeller_id)
    if labeller.id == admin.id and (body.active is False or body.role == "labeller"):
        raise HTTPException(status.HTTP_409_CONFLICT, "You cannot deactivate or demote yourself; ask another admin.")
    if body.active is not None:
        labeller.active = body.active
    if body.role is not None:
        labeller.role = body.role
    session.flush()
    return LabellerPublic.model_validate(labeller)
