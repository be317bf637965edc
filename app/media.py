"""Clip files from the data dir, with HTTP Range (browsers seek and loop videos with it).

Only signed-in labellers may fetch clips, and only media files that resolve inside
``settings.data_dir``: the data dir also holds the database and the trainer's
checkpoints, so anything that is not a video/image by suffix, a dot-file, or a path
that escapes the directory (``..``, an absolute path, a symlink pointing outside) is a
404, the same answer as a missing file, so that probing learns nothing. A clip of a
paused or finished experiment is a 404 to labellers too (admins still get it).
"""

from __future__ import annotations

import email.utils
import hashlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from fastapi import APIRouter, Request, Response
from fastapi.responses import StreamingResponse
from sqlalchemy import bindparam, select

from app.api.deps import CurrentLabeller, DatabaseDep, SettingsDep
from app.db import Database
from app.models import Clip, Experiment

router = APIRouter(tags=["media"])

# Suffix -> Content-Type. An allow-list, not mimetypes.guess_type: the data dir holds
# preflab.db, segment .npz files and checkpoints, none of which a labeller may download.
MEDIA_TYPES: dict[str, str] = {
    ".mp4": "video/mp4",
    ".m4v": "video/mp4",
    ".webm": "video/webm",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
}

CHUNK_BYTES = 64 * 1024
# Clips are written once under an idempotent key and never edited in place; a private
# cache (the labeller's browser only: the route needs credentials) with revalidation
# by ETag lets undo/replay reuse what the browser already holds.
CACHE_CONTROL = "private, max-age=3600"


class RangeNotSatisfiable(Exception):
    """The Range header is malformed or asks for bytes past the end of the file."""


def resolve_media_path(data_dir: Path, relative: str) -> Path | None:
    """The regular file ``relative`` names inside ``data_dir``, or None if it may not be served.

    ``Path.resolve`` follows every symlink, so a link inside the data dir that points
    outside resolves outside and is refused; links that stay inside are fine.
    """
    if not relative or "\x00" in relative or "\\" in relative:
        return None
    parts = relative.split("/")
    if relative.startswith("/") or any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        return None
    if Path(parts[-1]).suffix.lower() not in MEDIA_TYPES:
        return None
    try:
        root = data_dir.resolve(strict=True)
        target = (root / relative).resolve(strict=True)
    except (OSError, RuntimeError):  # missing, a symlink loop, a name too long
        return None
    if not target.is_relative_to(root) or target == root:
        return None
    if target.suffix.lower() not in MEDIA_TYPES:  # a link named .mp4 pointing at preflab.db
        return None
    return target


def parse_range(header: str, size: int) -> tuple[int, int] | None:
    """``(start, end_inclusive)`` for a single ``bytes=`` range, or None to send the whole file.

    RFC 9110 lets a server ignore ranges it will not serve: a unit other than bytes, and
    multi-range requests (browsers never send them for video), get the full 200 answer.
    A malformed or unsatisfiable byte range raises RangeNotSatisfiable (416).
    """
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes":
        return None
    spec = spec.strip()
    if "," in spec:
        return None
    first, dash, last = spec.partition("-")
    first, last = first.strip(), last.strip()
    if not dash or (first and not first.isdigit()) or (last and not last.isdigit()) or not (first or last):
        raise RangeNotSatisfiable(header)
    if not first:  # suffix: the last N bytes
        n = int(last)
        if n == 0 or size == 0:
            raise RangeNotSatisfiable(header)
        return max(size - n, 0), size - 1
    start = int(first)
    end = size - 1 if not last else min(int(last), size - 1)
    if start >= size or (last and int(last) < start):
        raise RangeNotSatisfiable(header)
    return start, end


def _etag(st: os.stat_result) -> str:
    return '"' + hashlib.sha1(f"{st.st_ino}-{st.st_size}-{st.st_mtime_ns}".encode()).hexdigest()[:20] + '"'


def _not_modified(request: Request, etag: str, mtime: float) -> bool:
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None:
        tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
        return etag in tags or "*" in tags
    if_modified_since = request.headers.get("if-modified-since")
    if if_modified_since:
        try:
            since = email.utils.parsedate_to_datetime(if_modified_since).timestamp()
        except (TypeError, ValueError):
            return False
        return int(mtime) <= since
    return False


def _range_applies(request: Request, etag: str, last_modified: str) -> bool:
    """If-Range: serve the range only if the client's copy is still this file."""
    if_range = request.headers.get("if-range")
    return if_range is None or if_range.strip() in (etag, last_modified)


def _read_chunks(path: Path, start: int, length: int) -> Iterator[bytes]:
    with open(path, "rb") as f:
        f.seek(start)
        while length > 0:
            chunk = f.read(min(CHUNK_BYTES, length))
            if not chunk:  # the file shrank underneath us; stop rather than hang
                return
            length -= len(chunk)
            yield chunk


_CLIP_STATUS = (
    select(Experiment.status)
    .join(Clip, Clip.experiment_id == Experiment.id)
    .where(Clip.video_path == bindparam("path"))
    .limit(1)
)


def _of_hidden_experiment(db: Database, path: str) -> bool:
    """Whether ``path`` is a clip of an experiment labellers may not see (paused or done);
    files that are no experiment's clip are judged by the path rules alone."""
    with db.read_engine.connect() as conn:
        status = conn.execute(_CLIP_STATUS, {"path": path}).scalar()
    return status is not None and status != "active"


def _not_found() -> Response:
    return Response("No such clip.", status_code=404, media_type="text/plain")


# HEAD shares the handler; only GET is listed in the OpenAPI schema (one operation id).
@router.head("/media/{path:path}", include_in_schema=False)
@router.get(
    "/media/{path:path}",
    responses={
        206: {"description": "The bytes a `Range` header asked for."},
        304: {"description": "Unchanged since the `If-None-Match` / `If-Modified-Since` the browser sent."},
        401: {"description": "Not signed in."},
        404: {"description": "No such clip, or a path that may not be served (the same answer)."},
        416: {"description": "A `Range` past the end of the file, or malformed."},
    },
)
def media(path: str, request: Request, labeller: CurrentLabeller, settings: SettingsDep, db: DatabaseDep) -> Response:
    """A clip (or poster image) from the data dir; supports Range, If-Range, ETag and HEAD."""
    target = resolve_media_path(settings.data_dir, path)
    if target is None:
        return _not_found()
    if labeller.role != "admin" and _of_hidden_experiment(db, path):
        return _not_found()  # a paused or finished experiment's clips, as if they did not exist
    try:
        st = target.stat()
    except OSError:
        return _not_found()
    if not stat.S_ISREG(st.st_mode):
        return _not_found()

    size = st.st_size
    etag = _etag(st)
    last_modified = email.utils.formatdate(st.st_mtime, usegmt=True)
    headers = {
        "Accept-Ranges": "bytes",
        "ETag": etag,
        "Last-Modified": last_modified,
        "Cache-Control": CACHE_CONTROL,
        "X-Content-Type-Options": "nosniff",
    }
    media_type = MEDIA_TYPES[target.suffix.lower()]

    if _not_modified(request, etag, st.st_mtime):
        return Response(status_code=304, headers=headers)

    byte_range: tuple[int, int] | None = None
    range_header = request.headers.get("range")
    if range_header and _range_applies(request, etag, last_modified):
        try:
            byte_range = parse_range(range_header, size)
        except RangeNotSatisfiable:
            headers["Content-Range"] = f"bytes */{size}"
            return Response(status_code=416, headers=headers)

    if byte_range is None:
        status_code, start, length = 200, 0, size
    else:
        start, end = byte_range
        status_code, length = 206, end - start + 1
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    headers["Content-Length"] = str(length)

    if request.method == "HEAD":
        return Response(status_code=status_code, headers=headers, media_type=media_type)
    return StreamingResponse(
        _read_chunks(target, start, length), status_code=status_code, headers=headers, media_type=media_type
    )
