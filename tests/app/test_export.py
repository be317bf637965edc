"""Label export: the rows, the three formats, filters and paging (app/export.py and the route)."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json

import pytest
from sqlalchemy import update

from app.assignment import next_assignments
from app.export import FIELDS, SCHEMA_VERSION, ExportFilter, iter_export, iter_rows
from app.labelling import submit_label
from app.models import Experiment, Label
from tests.app.api_support import add_labeller, bearer, client, opened, seed


@pytest.fixture
def labelled(migrated_url):
    """Two experiments; ann labels 4 pairs of the first, bob 2 of the first and 1 of the second."""
    first = seed(migrated_url, 6, name="hop")
    second = seed(migrated_url, 2, name="walk")
    ann, _ = add_labeller(migrated_url, "ann")
    bob, _ = add_labeller(migrated_url, "bob")
    plan = [(ann, first, "left"), (ann, first, "right"), (bob, first, "equal"), (ann, first, "skip"),
            (bob, first, "cant_tell"), (ann, first, "left"), (bob, second, "right")]
    with opened(migrated_url) as db:
        for lid, seeded, choice in plan:
            with db.session() as s:
                a = next_assignments(s, lid, s.get(Experiment, seeded.experiment_id), 1, lease_seconds=600)[0]
                submit_label(s, lid, a.id, choice, 700)
    return dict(url=migrated_url, first=first, second=second, ann=ann, bob=bob)


def rows(url: str, **filt) -> list[dict]:
    with opened(url) as db, db.read_session() as s:
        return list(iter_rows(s, ExportFilter(**filt), batch_size=2))


def test_rows_carry_the_contract_fields(labelled):
    out = rows(labelled["url"])
    assert len(out) == 7
    assert [r["label_id"] for r in out] == sorted(r["label_id"] for r in out)
    for r in out:
        assert tuple(r) == FIELDS and r["schema_version"] == SCHEMA_VERSION
        assert {r["left_clip_id"], r["right_clip_id"]} == {r["clip_a_id"], r["clip_b_id"]}
        expected = {"left": r["left_clip_id"], "right": r["right_clip_id"]}.get(r["choice"])
        assert r["chosen_clip_id"] == expected
        assert r["created_at"].endswith("Z") and r["response_ms"] == 700
    assert {r["labeller"] for r in out} == {"ann", "bob"}


def test_filters_and_paging(labelled):
    url, first, ann = labelled["url"], labelled["first"], labelled["ann"]
    everything = rows(url)
    assert len(rows(url, experiment_id=first.experiment_id)) == 6
    assert {r["labeller_id"] for r in rows(url, labeller_id=ann)} == {ann}
    cut = everything[2]["label_id"]
    assert [r["label_id"] for r in rows(url, since_id=cut)] == [r["label_id"] for r in everything[3:]]
    # offset/limit page over the filtered rows, across keyset batches (batch_size=2).
    assert [r["label_id"] for r in rows(url, offset=1, limit=5)] == [r["label_id"] for r in everything[1:6]]
    assert rows(url, offset=10) == []
    assert rows(url, limit=0) == []
    # since filters on updated_at: move one label into the future and ask for it.
    future = dt.datetime.now(dt.timezone.utc) + dt.timedelta(hours=1)
    with opened(url) as db, db.session() as s:
        s.execute(update(Label).where(Label.id == cut).values(updated_at=future))
    assert [r["label_id"] for r in rows(url, since=future - dt.timedelta(seconds=1))] == [cut]


def test_formats_parse_back_to_the_same_rows(labelled):
    url = labelled["url"]
    expected = rows(url)
    with opened(url) as db:
        with db.read_session() as s:
            jsonl = "".join(iter_export(s, "jsonl", ExportFilter()))
        with db.read_session() as s:
            as_json = "".join(iter_export(s, "json", ExportFilter()))
        with db.read_session() as s:
            as_csv = "".join(iter_export(s, "csv", ExportFilter()))
    assert [json.loads(line) for line in jsonl.splitlines()] == expected
    assert json.loads(as_json) == expected
    parsed = list(csv.DictReader(io.StringIO(as_csv)))
    assert [int(r["label_id"]) for r in parsed] == [r["label_id"] for r in expected]
    assert parsed[2]["chosen_clip_id"] == ""  # equal: no chosen clip
    assert tuple(parsed[0]) == FIELDS


def test_export_of_nothing_is_valid_in_every_format(migrated_url):
    with opened(migrated_url) as db:
        for fmt, check in [("json", lambda t: json.loads(t) == []), ("jsonl", lambda t: t == ""),
                           ("csv", lambda t: t.strip() == ",".join(FIELDS))]:
            with db.read_session() as s:
                assert check("".join(iter_export(s, fmt, ExportFilter()))), fmt


def test_route_streams_with_filters(labelled, tmp_path):
    _, admin = add_labeller(labelled["url"], "root", "admin")
    with client(labelled["url"], tmp_path / "data") as c:
        r = c.get("/api/v1/labels/export", params={"format": "csv", "labeller_id": labelled["bob"]}, headers=bearer(admin))
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        assert "attachment" in r.headers["content-disposition"]
        assert len(list(csv.DictReader(io.StringIO(r.text)))) == 3
        r = c.get("/api/v1/labels/export", params={"format": "jsonl", "limit": 2, "offset": 1}, headers=bearer(admin))
        assert [json.loads(x)["label_id"] for x in r.text.splitlines()] == [r_["label_id"] for r_ in rows(labelled["url"])[1:3]]
        since = "2000-01-01T00:00:00Z"
        assert len(c.get("/api/v1/labels/export", params={"format": "json", "since": since}, headers=bearer(admin)).json()) == 7
        assert c.get("/api/v1/labels/export", params={"format": "xml"}, headers=bearer(admin)).status_code == 422
        naive = c.get("/api/v1/labels/export", params={"since": "2026-01-01T00:00:00"}, headers=bearer(admin))
        assert naive.status_code == 422
        (error,) = naive.json()["detail"]
        assert error["loc"] == ["query", "since"] and "needs a timezone" in error["msg"]


def test_csv_cells_never_start_a_spreadsheet_formula(migrated_url, tmp_path):
    """A labeller named like a formula: the CSV cell is prefixed with a quote (OWASP), the
    JSON export keeps the name as it is, numbers (negative ones too) are left alone."""
    seeded = seed(migrated_url, 6, name="hop")
    names = ["=HYPERLINK(\"http://x\")", "@SUM(A1)", "+1+2", "-3", "\tx"]
    with opened(migrated_url) as db:
        for name in names:
            lid, _ = add_labeller(migrated_url, name)
            with db.session() as s:
                (a,) = next_assignments(s, lid, s.get(Experiment, seeded.experiment_id), 1, lease_seconds=600)
                submit_label(s, lid, a.id, "left", 700)
    _, admin = add_labeller(migrated_url, "root", "admin")
    with client(migrated_url, tmp_path / "data") as c:
        as_csv = c.get("/api/v1/labels/export", params={"format": "csv"}, headers=bearer(admin)).text
        as_json = c.get("/api/v1/labels/export", params={"format": "json"}, headers=bearer(admin)).json()
    parsed = list(csv.DictReader(io.StringIO(as_csv)))
    assert [r["labeller"] for r in parsed] == ["'" + n for n in names]
    assert [r["labeller"] for r in as_json] == names
    assert all(int(r["label_id"]) > 0 and int(r["response_ms"]) == 700 for r in parsed)


def test_the_preference_rows_give_a_slightly_label_its_soft_target(migrated_url):
    """What the Minari export writes: a "slightly" label's target is the experiment's
    slight_preference_target (for the chosen clip), a "much" or plain one the hard target."""
    from app.export import preference_rows

    seeded = seed(migrated_url, 4, name="strong")
    with opened(migrated_url) as db, db.session() as s:
        s.get(Experiment, seeded.experiment_id).config = {"preference_strength": True, "slight_preference_target": 0.8}
    ann, _ = add_labeller(migrated_url, "ann")
    answers = [("left", "slightly"), ("right", "slightly"), ("left", "much"), ("equal", None)]
    with opened(migrated_url) as db:
        for choice, strength in answers:
            with db.session() as s:
                a = next_assignments(s, ann, s.get(Experiment, seeded.experiment_id), 1, lease_seconds=600)[0]
                submit_label(s, ann, a.id, choice, 700, strength=strength)
        with db.read_session() as s:
            labels, _ = preference_rows(s, ExportFilter(experiment_id=seeded.experiment_id))
    assert [(r["choice"], r["strength"], r["target"]) for r in labels] == [
        ("left", "slightly", 0.8), ("right", "slightly", pytest.approx(0.2)), ("left", "much", 1.0), ("equal", None, 0.5)]
