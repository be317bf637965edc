"""Who the caller is."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CurrentLabeller
from app.api.schemas import MePublic

router = APIRouter(prefix="/me", tags=["me"])


@router.get("")
def read_me(labeller: CurrentLabeller) -> MePublic:
    """The signed-in labeller: id, name and role."""
    return MePublic.model_validate(labeller)
