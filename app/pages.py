"""HTML pages (Jinja2): sign-in, the labelling page, dashboards."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(include_in_schema=False)
