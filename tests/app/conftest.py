"""Fixtures shared by the tests in tests/app."""

from __future__ import annotations

import pytest

from tests.app.api_support import add_labeller, bearer, client


@pytest.fixture
def api(migrated_url, tmp_path):
    """The app in-process on a migrated database (SQLite and PostgreSQL), with an admin
    and a labeller: (client, admin's headers, ann's headers, the database url)."""
    _, admin = add_labeller(migrated_url, "root", "admin")
    _, ann = add_labeller(migrated_url, "ann")
    with client(migrated_url, tmp_path / "data") as c:
        yield c, bearer(admin), bearer(ann), migrated_url
