"""``preflab study``: create, list, show, close/open and participants, on SQLite and PostgreSQL;
what the API refuses is refused here too, with a message and a non-zero exit."""

from __future__ import annotations

import re

from sqlalchemy import func, select

from app.models import Experiment, Participant, Study
from app.studies.participants import join
from tests.app.api_support import opened
from tests.app.test_cli import cli_env, preflab  # noqa: F401  (the fixture, re-used)


def _experiment(url: str, name: str = "hop") -> int:
    with opened(url) as db, db.session() as s:
        exp = Experiment(name=name, env_id="Hopper-v5", description="hop")
        s.add(exp)
        s.flush()
        return exp.id


def _studies(url: str) -> list[Study]:
    with opened(url) as db, db.read_session() as s:
        rows = list(s.scalars(select(Study).order_by(Study.id)))
        s.expunge_all()
    return rows


def test_create_prints_the_link_and_list_show_close_open_participants(cli_env, tmp_path):  # noqa: F811
    exp_id = _experiment(cli_env)
    consent = tmp_path / "consent.txt"
    consent.write_text("You agree that your answers are kept.\nWith your id.")
    r = preflab("study", "create", "--experiment", "hop", "--quota", "20", "--code", "C0DE",
                "--instructions", "Pick the better hop.", "--consent-file", str(consent))
    assert r.exit_code == 0, r.output
    [study] = _studies(cli_env)
    assert (study.experiment_id, study.quota, study.completion_code, study.completion_url) == (exp_id, 20, "C0DE", None)
    assert study.consent == "You agree that your answers are kept.\nWith your id."
    assert study.instructions == "Pick the better hop."
    assert f"link:         http://127.0.0.1:8123/s/{study.slug}" in r.output
    assert "?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}" in r.output

    r = preflab("study", "create", "--experiment", str(exp_id), "--quota", "5", "--redirect",
                "https://app.prolific.com/submissions/complete?cc=XYZ", "--participant-param", "workerId",
                "--study-param", "none", "--session-param", "assignmentId", "--base-url", "https://label.example.org/")
    assert r.exit_code == 0, r.output
    second = _studies(cli_env)[1]
    assert (second.participant_param, second.study_param, second.session_param) == ("workerId", None, "assignmentId")
    assert f"https://label.example.org/s/{second.slug}" in r.output and "?workerId={{%workerId%}}&assignmentId=" in r.output

    with opened(cli_env) as db:
        join(db, study, "5f1e2d3c4b5a69788796a5b4", "st", None)
    listed = preflab("study", "list", "--experiment", "hop")
    assert listed.exit_code == 0
    assert re.search(rf"study {second.id} .*\n.*\n.*\n.*\n.*\nstudy {study.id} ", listed.output), listed.output
    assert "participants: 1 (consented 0, completed 0)" in listed.output

    shown = preflab("study", "show", study.slug)
    assert shown.exit_code == 0 and f"study {study.id} (experiment {exp_id}): open, quota 20" in shown.output
    assert "completion:   code C0DE" in shown.output

    assert preflab("study", "close", str(study.id)).exit_code == 0
    assert _studies(cli_env)[0].status == "closed" and _studies(cli_env)[0].closed_at is not None
    assert "closed" in preflab("study", "show", str(study.id)).output
    assert preflab("study", "open", str(study.id)).exit_code == 0
    assert _studies(cli_env)[0].status == "open" and _studies(cli_env)[0].closed_at is None

    people = preflab("study", "participants", str(study.id))
    assert people.exit_code == 0 and "5f1e2d3c4b5a69788796a5b4" in people.output and "labels=0" in people.output


def test_create_refuses_what_the_api_refuses_and_stores_nothing(cli_env, tmp_path):  # noqa: F811
    _experiment(cli_env)
    cases = [
        (["--quota", "3"], "completion_code, completion_url or both"),
        (["--quota", "0", "--code", "X"], "--quota 0 is refused"),
        (["--quota", "3", "--redirect", "ftp://example.org/x"], "--redirect"),
        (["--quota", "3", "--code", "X", "--participant-param", "no spaces"], "--participant-param"),
        (["--quota", "3", "--code", "X", "--consent", "a", "--consent-file", str(tmp_path / "c.txt")], "not both"),
        (["--quota", "3", "--code", "X", "--consent-file", str(tmp_path / "missing.txt")], "cannot read it"),
    ]
    for args, says in cases:
        r = preflab("study", "create", "--experiment", "hop", *args)
        assert r.exit_code == 2 and says in r.output, (args, r.output)
    r = preflab("study", "create", "--experiment", "nope", "--quota", "3", "--code", "X")
    assert r.exit_code == 1 and "No experiment 'nope'" in r.output
    r = preflab("study", "close", "999")
    assert r.exit_code == 1 and "No study '999'" in r.output
    with opened(cli_env) as db, db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(Study)) == 0
        assert s.scalar(select(func.count()).select_from(Participant)) == 0


def test_a_new_slug_never_starts_with_a_dash_so_the_cli_takes_it(cli_env, monkeypatch):  # noqa: F811
    """token_urlsafe starts with "-" once in 64 draws; `preflab study show -x…` would read it as an option."""
    import secrets

    from app.studies import admin

    drawn = iter(["-starts-with-a-dash-aaa", "plain-slug-of-22-chars"])
    with monkeypatch.context() as patched:
        patched.setattr(secrets, "token_urlsafe", lambda n: next(drawn))
        assert admin.new_slug() == "plain-slug-of-22-chars"
    _experiment(cli_env)
    created = preflab("study", "create", "--experiment", "hop", "--quota", "3", "--code", "C")
    assert created.exit_code == 0, created.output
    [study] = _studies(cli_env)
    assert not study.slug.startswith("-")
    shown = preflab("study", "show", study.slug)
    assert shown.exit_code == 0 and "quota 3" in shown.output
