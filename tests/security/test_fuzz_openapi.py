"""Fuzz the REST API from its own OpenAPI schema (schemathesis) against a real uvicorn.

Every operation gets generated requests, valid ones (positive mode: the server must not
fail and its answer must match the schema it publishes) and invalid ones (negative mode:
the server must refuse them with a 4xx, never a 5xx). The admin token is used so that
every route is reachable; if a generated request rotates the admin's own token, the
test mints a new one directly in the database and goes on.
"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
)

from tests.app.api_support import add_labeller, opened, seed  # noqa: E402
from tests.conftest import make_admin  # noqa: E402

pytestmark = pytest.mark.slow

POSITIVE_EXAMPLES = 12
NEGATIVE_EXAMPLES = 8


def _remint_admin(url: str, admin_id: int) -> str:
    from app.auth import rotate_token
    from app.models import Labeller

    with opened(url) as db, db.session() as s:
        admin = s.get(Labeller, admin_id)
        admin.active, admin.role = True, "admin"
        return rotate_token(s, admin)


def test_fuzz_every_operation_no_5xx_and_schema_conformant(live_server):
    url = live_server.database_url
    seed(url, 4, labels_wanted=2)
    add_labeller(url, "fuzz-labeller")
    token = {"value": make_admin(url, "fuzz-admin")}
    with opened(url) as db, db.session() as s:
        from sqlalchemy import select

        from app.models import Labeller

        admin_id = s.scalar(select(Labeller.id).where(Labeller.name == "fuzz-admin"))

    schema = schemathesis.openapi.from_url(live_server.url + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 20, "the schema lost operations"
    tried: dict[str, int] = {}

    for operation in operations:
        for mode, n, checks in (
            (GenerationMode.POSITIVE, POSITIVE_EXAMPLES, [not_a_server_error, response_schema_conformance, content_type_conformance]),
            (GenerationMode.NEGATIVE, NEGATIVE_EXAMPLES, [not_a_server_error]),
        ):

            @settings(max_examples=n, deadline=None, database=None, derandomize=True,
                      suppress_health_check=list(HealthCheck))
            @given(case=operation.as_strategy(generation_mode=mode))
            def run(case):  # type: ignore[no-untyped-def]
                headers = {"Authorization": f"Bearer {token['value']}"}
                response = case.call(base_url=live_server.url, headers=headers, timeout=15)
                if response.status_code == 401:
                    token["value"] = _remint_admin(url, admin_id)
                case.validate_response(response, checks=checks, headers=headers)
                tried[operation.label] = tried.get(operation.label, 0) + 1

            try:
                run()
            except Unsatisfiable:
                # No parameters or body to break (GET /me): nothing negative to generate.
                assert mode is GenerationMode.NEGATIVE, operation.label

    assert len(tried) == len(operations)
    log = live_server.log_path.read_text()
    assert "Traceback" not in log, log[-3000:]
