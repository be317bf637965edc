"""The API's own pages in a real browser with the internet cut off: /docs and /redoc
render the OpenAPI from assets the server itself serves, and nothing is fetched from
anywhere else."""

from __future__ import annotations

from urllib.parse import urlparse


def _offline(page, server_url: str) -> list[str]:
    """Abort every request that is not to the server; returns the aborted URLs."""
    host = urlparse(server_url).netloc
    outside: list[str] = []

    def route(r):
        if urlparse(r.request.url).netloc == host:
            r.continue_()
        else:
            outside.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    return outside


def test_swagger_ui_and_redoc_work_without_the_internet(sqlite_live_server, page):
    server = sqlite_live_server
    outside = _offline(page, server.url)
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".opblock-summary-path:has-text('/api/v1/labels/export')")
    assert page.locator(".opblock").count() > 20  # every route of the API, listed
    page.goto(f"{server.url}/redoc")
    # Its menu of operations (a selector wait: the page's CSP forbids the eval a JS predicate needs).
    page.locator("li[data-item-id]").nth(20).wait_for(state="attached")  # folded menus hide most
    assert page.get_by_text("/api/v1/labels/export").count() > 0
    assert outside == [] and page.js_errors == []
    icon = page.request.get(f"{server.url}/favicon.ico")
    assert icon.ok and icon.headers["content-type"].startswith("image/svg+xml")
