"""Builds the FastAPI application: ``create_app()`` is what uvicorn and the tests run."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.middleware.sessions import SessionMiddleware

from app.db import Database
from app.settings import Settings, get_settings

ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
TEMPLATES_DIR = ROOT / "templates"


def create_app(settings: Settings | None = None, database: Database | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.check_secret()
    database = database or Database(settings)

    from app.api.main import api_router
    from app.dashboard import router as dashboard_router
    from app.media import router as media_router
    from app.pages import router as pages_router

    @asynccontextmanager
    async def lifespan(_app: FastAPI):  # type: ignore[no-untyped-def]
        yield
        database.dispose()

    application = FastAPI(
        lifespan=lifespan,
        title="preflab",
        version="0.1.0",
        description="Label pairs of agent clips; export preferences; feed the trainer.",
    )
    application.state.settings = settings
    application.state.database = database
    application.add_middleware(
        SessionMiddleware,
        secret_key=settings.secret,
        session_cookie="preflab_session",
        same_site="lax",
        https_only=False,
        max_age=14 * 24 * 3600,
    )
    from app.api.main import BodySizeLimitMiddleware

    application.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    from app.errors import install_error_handlers

    install_error_handlers(application)  # 422 for out-of-range ids, 503 when the database is down
    application.include_router(api_router)
    application.include_router(pages_router)
    application.include_router(media_router)
    application.include_router(dashboard_router)
    application.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @application.get("/healthz", include_in_schema=False)
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    return application


def app_factory() -> FastAPI:
    """For ``uvicorn --factory app.main:app_factory`` (settings from the environment)."""
    return create_app()
