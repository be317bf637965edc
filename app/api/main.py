"""Gathers the REST routers under /api/v1 (one file per resource in routes/)."""

from __future__ import annotations

from fastapi import APIRouter

api_router = APIRouter(prefix="/api/v1")
