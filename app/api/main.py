"""Gathers the REST routers under /api/v1 (one file per resource in routes/), and the body-size guard."""

from __future__ import annotations

import json

from fastapi import APIRouter
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.routes import clips, comparisons, experiments, export, labellers, labels, me, quality, queue
from app.api.routes import status as status_routes
from app.api.routes import studies as study_routes
from app.api.schemas import ADMIN_ONLY, EVERY_ROUTE, Problem
from app.input_guard import declared_length

_ADMIN_404 = {**ADMIN_ONLY, 404: {"model": Problem, "description": "No such experiment (or labeller)."}}
api_router = APIRouter(prefix="/api/v1", responses=EVERY_ROUTE)
api_router.include_router(me.router)
api_router.include_router(experiments.router)  # its create and change routes say ADMIN_ONLY
api_router.include_router(queue.router)
api_router.include_router(clips.router, responses=_ADMIN_404)
api_router.include_router(comparisons.router, responses=_ADMIN_404)
api_router.include_router(export.router, responses=ADMIN_ONLY)  # before labels: /labels/export is not a label id
api_router.include_router(labels.router)
api_router.include_router(labellers.router, responses=_ADMIN_404)
api_router.include_router(quality.router, responses=_ADMIN_404)
api_router.include_router(status_routes.router, responses=_ADMIN_404)
api_router.include_router(study_routes.router, responses=ADMIN_ONLY)


class BodySizeLimitMiddleware:
    """Answers 413 to request bodies over ``max_body_bytes``, before the app reads them all.

    Checks Content-Length up front, and counts bytes as they arrive for chunked bodies
    (which have no Content-Length). Past the limit, reading the body raises a 413
    HTTPException, which FastAPI passes through to its error handler.
    """

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        declared = declared_length(scope)
        if declared is not None and declared > limit:
            await self._reject(send)
            return
        seen = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise HTTPException(413, self.message)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except HTTPException as exc:
            if exc.status_code != 413 or started:
                raise
            await self._reject(send)

    @property
    def message(self) -> str:
        return (
            f"Request body is larger than {self.max_body_bytes} bytes (PREFLAB_MAX_BODY_BYTES); send smaller batches."
        )

    async def _reject(self, send: Send) -> None:
        body = json.dumps({"detail": self.message}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
            }
        )
        await send({"type": "http.response.body", "body": body})
