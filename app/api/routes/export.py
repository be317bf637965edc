"""Label export (admin only), streamed: JSON, JSONL or CSV with filters and paging."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from app.api.deps import AdminUser, DatabaseDep
from app.db import Database
from app.errors import unprocessable
from app.export import FORMATS, MEDIA_TYPES, ExportFilter, Format, iter_export

router = APIRouter(prefix="/labels", tags=["export"])

# The export streams, so an error while binding a filter would cut the response off
# half-way: numbers are bounded here, to what the id columns (32-bit INTEGER on
# PostgreSQL) and LIMIT/OFFSET (64-bit) hold, and refused with a 422 before streaming.
MAX_ID = 2**31 - 1
MAX_INT64 = 2**63 - 1


def _stream(db: Database, fmt: Format, filt: ExportFilter) -> Iterator[str]:
    # Its own read-only session, opened when streaming starts and closed when it ends:
    # the response outlives the route function.
    with db.read_session() as session:
        yield from iter_export(session, fmt, filt)


@router.get(
    "/export",
    response_class=StreamingResponse,
    responses={200: {"content": {m: {} for m in MEDIA_TYPES.values()}, "description": "The labels, streamed."}},
)
def export_labels(
    _admin: AdminUser,
    db: DatabaseDep,
    format: Format = Query("jsonl", description=f"One of {', '.join(FORMATS)}."),
    experiment_id: int | None = Query(None, ge=-MAX_ID, le=MAX_ID),
    labeller_id: int | None = Query(None, ge=-MAX_ID, le=MAX_ID),
    since_id: int | None = Query(None, ge=-MAX_ID, le=MAX_ID, description="Only labels with id > since_id."),
    since: dt.datetime | None = Query(
        None, description="Only labels created or changed at/after this time (ISO 8601)."
    ),
    offset: int = Query(0, ge=0, le=MAX_INT64),
    limit: int | None = Query(None, ge=1, le=MAX_INT64),
) -> StreamingResponse:
    """Export labels, oldest first, as a stream (rows carry schema_version)."""
    if since is not None and since.tzinfo is None:
        raise unprocessable(("query", "since"), "since needs a timezone, e.g. 2026-12-13T10:00:00Z")
    filt = ExportFilter(
        experiment_id=experiment_id, labeller_id=labeller_id, since_id=since_id, since=since, offset=offset, limit=limit
    )
    name = f"labels{'-e' + str(experiment_id) if experiment_id is not None else ''}.{format}"
    return StreamingResponse(
        _stream(db, format, filt),
        media_type=MEDIA_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )
