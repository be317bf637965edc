"""Operator commands: serve, labeller, experiment, export (configured by PREFLAB_* env vars)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from app.auth import find_labeller_by_token
from app.models import Experiment, Labeller
from app.settings import get_settings
from preflab.serverproc import stop
from tests.app.api_support import opened
from tests.conftest import free_port, server_env

runner = CliRunner()


@pytest.fixture
def cli_env(migrated_url, tmp_path, monkeypatch):
    monkeypatch.setenv("PREFLAB_DATABASE_URL", migrated_url)
    monkeypatch.setenv("PREFLAB_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("PREFLAB_PORT", "8123")
    get_settings.cache_clear()
    yield migrated_url
    get_settings.cache_clear()


def preflab(*args: str):  # type: ignore[no-untyped-def]
    from preflab.cli import app

    return runner.invoke(app, list(args))


def token_from(output: str) -> str:
    line = next(l for l in output.splitlines() if l.startswith("token for"))
    return line.rsplit(" ", 1)[-1]


def find_issued(url: str, name: str):
    from sqlalchemy import select

    with opened(url) as db, db.read_session() as s:
        return s.scalar(select(Labeller.token_issued_at).where(Labeller.name == name))


def test_labeller_add_list_rotate_deactivate(cli_env):
    r = preflab("labeller", "add", "alice", "--admin")
    assert r.exit_code == 0, r.output
    token = token_from(r.output)
    assert f"http://127.0.0.1:8123/t/{token}" in r.output
    with opened(cli_env) as db, db.read_session() as s:
        alice = find_labeller_by_token(s, token)
        assert alice is not None and alice.role == "admin"
    # The operator is told when the link stops working (PREFLAB_TOKEN_TTL_DAYS, 30 by default).
    with opened(cli_env) as db, db.read_session() as s:
        end = find_labeller_by_token(s, token).token_expires_at
    assert end is not None and 29 < (end - find_issued(cli_env, "alice")).total_seconds() / 86400 <= 30
    assert f"It works until {end:%Y-%m-%d %H:%M} UTC" in r.output
    again = preflab("labeller", "add", "alice")
    assert again.exit_code == 1 and "exists" in again.output
    listed = preflab("labeller", "list").output
    assert "alice" in listed and f"token until {end:%Y-%m-%d %H:%M} UTC" in listed

    rotated = preflab("labeller", "rotate", "alice")
    new = token_from(rotated.output)
    assert preflab("labeller", "deactivate", "alice").exit_code == 0
    with opened(cli_env) as db, db.read_session() as s:
        assert find_labeller_by_token(s, token) is None  # rotated away
        assert find_labeller_by_token(s, new) is None  # deactivated
    assert preflab("labeller", "activate", "alice").exit_code == 0
    with opened(cli_env) as db, db.read_session() as s:
        assert find_labeller_by_token(s, new) is not None
    missing = preflab("labeller", "rotate", "nobody")
    assert missing.exit_code == 1 and "labeller list" in missing.output


def test_experiment_create_with_config_and_list(cli_env):
    r = preflab("experiment", "create", "--name", "hop", "--env", "Hopper-v5", "--description", "Hop forward.",
                "--config", '{"clip_fps": 30}', "--set", "segment_seconds=1.5", "--set", "query_strategy=uniform")
    assert r.exit_code == 0, r.output
    with opened(cli_env) as db, db.read_session() as s:
        exp = s.scalar(select(Experiment))
        assert exp.config == {"clip_fps": 30, "segment_seconds": 1.5, "query_strategy": "uniform"}
        assert exp.description == "Hop forward."
    assert "hop" in preflab("experiment", "list").output
    bad = preflab("experiment", "create", "--name", "x", "--env", "Hopper-v5", "--config", "{fps: 30}")
    assert bad.exit_code == 1 and "not valid JSON" in bad.output
    dup = preflab("experiment", "create", "--name", "hop", "--env", "Hopper-v5")
    assert dup.exit_code == 1 and "exists" in dup.output
    # A setting the worker would refuse is refused now, and no experiment is made of it.
    for setting, says in (("strategy=uniform", "unknown setting(s) strategy"), ("bc_floor=2", "bc_floor: Input should be less than or equal to 1"),
                          ("ppo_lr=fast", "ppo_lr: Input should be a valid number")):
        bad = preflab("experiment", "create", "--name", "odd", "--env", "Hopper-v5", "--set", setting)
        assert bad.exit_code == 1 and says in bad.output, bad.output
    with opened(cli_env) as db, db.read_session() as s:
        assert [e.name for e in s.scalars(select(Experiment))] == ["hop"]


def test_export_writes_the_same_rows_as_the_api(cli_env, tmp_path):
    from app.assignment import next_assignments
    from app.labelling import submit_label
    from tests.app.api_support import add_labeller, seed

    seeded = seed(cli_env, 3)
    ann, _ = add_labeller(cli_env, "ann")
    with opened(cli_env) as db:
        for choice in ("left", "skip", "right"):
            with db.session() as s:
                a = next_assignments(s, ann, s.get(Experiment, seeded.experiment_id), 1, lease_seconds=60)[0]
                submit_label(s, ann, a.id, choice)
    out = tmp_path / "labels.jsonl"
    r = preflab("export", "--format", "jsonl", "--experiment", "hopper", "--out", str(out))
    assert r.exit_code == 0, r.output
    rows = [json.loads(l) for l in out.read_text().splitlines()]
    assert [x["choice"] for x in rows] == ["left", "skip", "right"]
    later = preflab("export", "--format", "csv", "--since-id", str(rows[0]["label_id"]))
    assert later.exit_code == 0 and len(later.output.strip().splitlines()) == 3  # header + 2 rows
    assert preflab("export", "--format", "xml").exit_code == 1
    unknown = preflab("export", "--experiment", "nope")
    assert unknown.exit_code == 1 and "experiment list" in unknown.output


def test_commands_explain_a_missing_schema(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFLAB_DATABASE_URL", f"sqlite:///{tmp_path / 'empty.db'}")
    get_settings.cache_clear()
    try:
        r = preflab("labeller", "list")
    finally:
        get_settings.cache_clear()
    assert r.exit_code == 1 and "preflab db upgrade" in r.output
    assert not (tmp_path / "empty.db").exists()  # said so; created nothing


# Every command that opens the database (those whose job is to create it aside).
DATABASE_COMMANDS = [
    ["status"],
    ["status", "--experiment", "hop"],
    ["worker", "--experiment", "hop", "--max-seconds", "1"],
    ["worker", "--all", "--max-seconds", "1"],
    ["teach", "--experiment", "hop", "--token", "t", "--admin-token", "a"],
    ["experiment", "list"],
    ["experiment", "create", "--name", "hop", "--env", "Hopper-v5"],
    ["labeller", "add", "ann"],
    ["labeller", "list"],
    ["labeller", "rotate", "ann"],
    ["labeller", "deactivate", "ann"],
    ["labeller", "activate", "ann"],
    ["export", "--format", "csv"],
    ["config", "show", "--experiment", "hop"],
    ["policy", "export", "--experiment", "hop", "--out", "OUT"],
    ["serve", "--no-upgrade"],
]


def test_commands_on_a_data_dir_without_a_database_say_so_and_create_nothing(tmp_path, monkeypatch):
    wrong = tmp_path / "not-the-data-dir"
    monkeypatch.delenv("PREFLAB_DATABASE_URL", raising=False)
    monkeypatch.setenv("PREFLAB_DATA_DIR", str(wrong))
    monkeypatch.setenv("PREFLAB_DEV", "1")  # so that serve gets as far as the database
    get_settings.cache_clear()
    try:
        for command in DATABASE_COMMANDS:
            command = [str(tmp_path / "out") if a == "OUT" else a for a in command]
            r = preflab(*command)
            assert r.exit_code == 1, (command, r.output)
            assert f"No preflab database at {wrong.resolve() / 'preflab.db'}" in r.output, (command, r.output)
            assert "preflab up" in r.output and "preflab db upgrade" in r.output
            assert r.exception is None or isinstance(r.exception, SystemExit), (command, r.exception)
            assert not wrong.exists(), f"{command} created {sorted(wrong.rglob('*'))}"
    finally:
        get_settings.cache_clear()


@pytest.mark.postgres
def test_commands_on_an_empty_postgresql_database_say_so_and_create_no_table(pg_url, tmp_path, monkeypatch):
    from sqlalchemy import create_engine, inspect

    monkeypatch.setenv("PREFLAB_DATABASE_URL", pg_url)
    monkeypatch.setenv("PREFLAB_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    try:
        for command in (["status"], ["labeller", "add", "ann"], ["experiment", "create", "--name", "hop", "--env", "Hopper-v5"]):
            r = preflab(*command)
            assert r.exit_code == 1 and "No preflab database at postgresql" in r.output, (command, r.output)
            assert "no preflab schema" in r.output and "preflab db upgrade" in r.output
    finally:
        get_settings.cache_clear()
    engine = create_engine(pg_url)
    assert inspect(engine).get_table_names() == []
    engine.dispose()


def _refused(r, *says: str) -> None:  # type: ignore[no-untyped-def]
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception  # a message, not a traceback
    for text in says:
        assert text in r.output, r.output


def test_the_cli_refuses_the_names_and_settings_the_api_refuses(cli_env, tmp_path):
    from tests.conftest import make_admin, start_server

    bad_experiments = [  # (CLI arguments, the same body to the API, what the CLI says)
        (["--name", ""], {"name": ""}, "--name '' is refused"),
        (["--name", "a\tb"], {"name": "a\tb"}, "control character '\\t'"),
        (["--name", "x" * 101], {"name": "x" * 101}, "at most 100 characters"),
        (["--description", "x" * 10_001], {"description": "x" * 10_001}, "--description"),
    ]
    for args, _, says in bad_experiments:
        _refused(preflab("experiment", "create", "--env", "Hopper-v5", *(["--name", "ok"] if "--name" not in args else []), *args), says)
    for name, says in (("", "NAME '' is refused"), ("bo\nb", "control character '\\n'"), ("y" * 101, "at most 100")):
        _refused(preflab("labeller", "add", name), says)
    nan = preflab("experiment", "create", "--name", "ok", "--env", "Hopper-v5", "--set", "labels=NaN")
    assert nan.exit_code != 0 and "NaN" in nan.output
    # Nothing stored.
    with opened(cli_env) as db, db.read_session() as s:
        assert s.scalars(select(Experiment)).all() == []
    assert "No labellers yet" in preflab("labeller", "list").output

    # The API refuses the same bodies (one set of rules: app.api.schemas, app.input_guard).
    server = start_server(cli_env, tmp_path / "api-data", tmp_path / "uvicorn.log")
    try:
        admin = {"Authorization": f"Bearer {make_admin(cli_env)}"}
        for _, body, _ in bad_experiments:
            r = httpx.post(f"{server.url}/api/v1/experiments", json={"name": "ok", "env_id": "Hopper-v5", **body}, headers=admin)
            assert r.status_code == 422, (body, r.text)
        for name in ("", "bo\nb", "y" * 101):
            assert httpx.post(f"{server.url}/api/v1/labellers", json={"name": name}, headers=admin).status_code == 422
        raw = b'{"name": "ok", "env_id": "Hopper-v5", "config": {"labels": NaN}}'
        r = httpx.post(f"{server.url}/api/v1/experiments", content=raw, headers={**admin, "Content-Type": "application/json"})
        assert r.status_code == 422
    finally:
        server.stop()


def test_unknown_env_ids_are_refused_up_front_with_the_nearest_known_one(cli_env):
    """(`preflab expert train`: tests/trainer/experts/test_hyperparameters.py.)"""
    for command in (
        ["experiment", "create", "--name", "hop", "--env", "Hoper-v5"],
        ["config", "show", "--env", "Hoper-v5"],
        ["run", "--env", "Hoper-v5", "--out", "never-written"],
        ["demos", "import", "--format", "imitation", "missing.npz", "--out", "o.npz", "--env", "Hoper-v5"],
    ):
        r = preflab(*command)
        assert r.exit_code == 2, (command, r.output)
        flat = " ".join(r.output.replace("│", " ").split())
        assert "unknown gymnasium env id 'Hoper-v5' (did you mean 'Hopper-v5'?)" in flat, (command, r.output)
    not_mujoco = preflab("experiment", "create", "--name", "pole", "--env", "CartPole-v1")
    assert not_mujoco.exit_code == 2 and "'CartPole-v1' is not a MuJoCo env" in not_mujoco.output
    with opened(cli_env) as db, db.read_session() as s:
        assert s.scalars(select(Experiment)).all() == []
    assert not Path("never-written").exists()


def test_undecodable_bytes_on_the_command_line_are_a_message_not_a_traceback(tmp_path):
    env = server_env(f"sqlite:///{tmp_path / 'p.db'}", tmp_path / "data")
    assert subprocess.run([sys.executable, "-m", "preflab", "db", "upgrade"], env=env, capture_output=True).returncode == 0
    for argv in (["labeller", "add", b"caf\xe9"], ["experiment", "create", "--name", b"caf\xe9", "--env", "Hopper-v5"]):
        r = subprocess.run([sys.executable, "-m", "preflab", *argv], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert "lone UTF-16 surrogate" in r.stderr and "Traceback" not in r.stderr
    listed = subprocess.run([sys.executable, "-m", "preflab", "labeller", "list"], env=env, capture_output=True, text=True)
    assert "No labellers yet" in listed.stdout


def test_teach_says_when_the_server_refuses_its_token(cli_env, tmp_path):
    from tests.conftest import make_admin, start_server

    assert preflab("experiment", "create", "--name", "hop", "--env", "Hopper-v5").exit_code == 0
    server = start_server(cli_env, tmp_path / "api-data", tmp_path / "uvicorn.log")
    try:
        admin = make_admin(cli_env)
        r = preflab("teach", "--experiment", "hop", "--url", server.url, "--token", "not-a-token", "--admin-token", admin)
        assert r.exit_code == 1 and "refuses the teacher's token" in r.output, r.output
        closed = free_port()
        r = preflab("teach", "--experiment", "hop", "--url", f"http://127.0.0.1:{closed}", "--token", "t", "--admin-token", admin)
        assert r.exit_code == 1 and "does not answer" in r.output, r.output
    finally:
        server.stop()


def test_serve_refuses_the_placeholder_secret(tmp_path):
    env = server_env(f"sqlite:///{tmp_path / 'p.db'}", tmp_path / "data")
    env.pop("PREFLAB_SECRET")
    env["PREFLAB_DEV"] = "0"
    r = subprocess.run([sys.executable, "-m", "preflab", "serve"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "PREFLAB_SECRET" in r.stderr


def test_serve_migrates_and_answers(tmp_path):
    port = free_port()
    env = server_env(f"sqlite:///{tmp_path / 'p.db'}", tmp_path / "data", PREFLAB_PORT=str(port))
    proc = subprocess.Popen([sys.executable, "-m", "preflab", "serve", "--log-level", "warning", "--keep-alive", "1"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/api/v1/me", timeout=1)
                break
            except httpx.HTTPError:
                assert time.monotonic() < deadline, "preflab serve did not answer in 30 s"
                time.sleep(0.2)
        assert r.status_code == 401  # up, schema in place, asking for a token
        # An idle kept-alive connection is closed after --keep-alive seconds, not uvicorn's 5.
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            assert sock.recv(4096).startswith(b"HTTP/1.1 200")
            answered_at = time.monotonic()
            while sock.recv(4096):  # the rest of the answer, if it came in pieces, then the close
                pass
            assert time.monotonic() - answered_at < 4
    finally:
        stop(proc, grace_s=10)


def test_worker_all_gives_the_callers_sigterm_handler_back(cli_env):
    """`preflab worker --all` handles SIGTERM while it supervises; run in-process (a test, a
    program embedding the CLI) the caller's own handler is back once it returns."""
    import signal

    def mine(*_):  # type: ignore[no-untyped-def]
        return None

    before = signal.signal(signal.SIGTERM, mine)
    try:
        r = preflab("worker", "--all", "--max-seconds", "0.5")
        assert r.exit_code == 0, r.output
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, before)
