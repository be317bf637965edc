"""Builds the FastAPI application: ``create_app()`` is what uvicorn and the tests run."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.staticfiles import StaticFiles

from app.db import Database
from app.settings import Settings, get_settings

ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
TEMPLATES_DIR = ROOT / "templates"


def create_app(settings: Settings | None = None, database: Database | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.check_secret()
    from app.logredact import install_log_redaction

    install_log_redaction()  # no token in any log line of this process (app/logredact.py)
    database = database or Database(settings)

    from app.api.main import api_router
    from app.dashboard import router as dashboard_router
    from app.gold_page import router as gold_router
    from app.media import router as media_router
    from app.pages import router as pages_router
    from app.studies.pages import router as study_pages_router

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        yield
        database.dispose()

    application = FastAPI(
        lifespan=lifespan,
        title="preflab",
        version="0.1.0",
        description="Label pairs of agent clips; export preferences; feed the trainer.",
        docs_url=None,  # served below from local assets, not a CDN
        redoc_url=None,
    )
    application.state.settings = settings
    application.state.database = database
    from app.websession import WebSessionMiddleware

    application.add_middleware(WebSessionMiddleware)  # server-side browser sessions (app/websession.py)
    from app.api.main import BodySizeLimitMiddleware

    application.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    from app.errors import install_error_handlers

    install_error_handlers(application)  # 422 for out-of-range ids, 503 when the database is down
    application.include_router(api_router)
    application.include_router(pages_router)
    application.include_router(study_pages_router)  # /s/<slug>: study links (app/studies/)
    application.include_router(media_router)
    application.include_router(dashboard_router)
    application.include_router(gold_router)
    application.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    install_api_docs(application)

    @application.get("/healthz", include_in_schema=False)
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    return application


def install_api_docs(application: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc with their scripts and styles served by the app
    itself (the fastapi-offline package's copies), so they work without internet and
    load nothing from outside; and the favicon browsers ask for at /favicon.ico."""
    import fastapi_offline
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
    from fastapi.responses import FileResponse, HTMLResponse

    assets = Path(fastapi_offline.__file__).parent / "static"
    # The browser may load nothing from elsewhere (ReDoc's footer asks a CDN for a logo).
    only_here = {
        "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
        "script-src 'self' 'unsafe-inline'; worker-src 'self' blob:; font-src 'self' data:"
    }
    application.mount("/docs-assets", StaticFiles(directory=assets), name="docs-assets")
    openapi_url = application.openapi_url or "/openapi.json"

    @application.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_swagger_ui_html(
            openapi_url=root + openapi_url,
            title="preflab API",
            swagger_js_url=root + "/docs-assets/swagger-ui-bundle.js",
            swagger_css_url=root + "/docs-assets/swagger-ui.css",
            swagger_favicon_url=root + "/static/favicon.svg",
            oauth2_redirect_url=root + "/docs/oauth2-redirect",
        )
        page.headers.update(only_here)
        return page

    @application.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @application.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_redoc_html(
            openapi_url=root + openapi_url,
            title="preflab API",
            redoc_js_url=root + "/docs-assets/redoc.standalone.js",
            redoc_favicon_url=root + "/static/favicon.svg",
            with_google_fonts=False,
        )
        page.headers.update(only_here)
        return page

    @application.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(STATIC_DIR / "favicon.svg", media_type="image/svg+xml")


def app_factory() -> FastAPI:
    """For ``uvicorn --factory app.main:app_factory`` (settings from the environment)."""
    return create_app()
