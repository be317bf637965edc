"""docker-compose.yml and the Dockerfile, checked without a Docker engine.

What would break a ``docker compose up`` that no one can run here: a service command the
CLI does not have (or whose options it rejects), an environment variable that is not a
setting (silently ignored by pydantic-settings), a server and worker that do not share
the data volume, a migration that does not run first, and a PostgreSQL URL that does not
match the PostgreSQL service.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import typer.main
import yaml
from sqlalchemy.engine import make_url

import preflab.cli
from app.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
SETTING_VARS = {f"PREFLAB_{name.upper()}" for name in Settings.model_fields}
PREFLAB_SERVICES = ("migrate", "server", "worker")
# Typer ships its own copy of click (typer._click); take its UsageError from the public BadParameter.
UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")
INTERPOLATION = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}")


@pytest.fixture(scope="module")
def compose() -> dict:
    # safe_load resolves the &preflab anchor and the <<: merge keys.
    return yaml.safe_load(COMPOSE.read_text())


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}``, ``${VAR:-default}`` and ``${VAR:?error}`` (enough for this file)."""

    def sub(m: re.Match[str]) -> str:
        name, op, arg = m["name"], m["op"], m["arg"]
        if name in env and (env[name] or not (op or "").startswith(":")):
            return env[name]
        if op in (":-", "-"):
            return arg
        if op in (":?", "?"):
            raise ValueError(f"${{{name}}} is required: {arg}")
        return ""

    return INTERPOLATION.sub(sub, value)


def resolve(argv: list[str]):  # type: ignore[no-untyped-def]  # -> click Context
    """Parse ``argv`` with preflab's real click command tree, as the container would run it."""
    assert argv[0] == "preflab", f"{argv}: services run the preflab CLI"
    command = typer.main.get_command(preflab.cli.app)
    args, path = list(argv[1:]), ["preflab"]
    while getattr(command, "commands", None) is not None:  # a group: descend by name
        assert args, f"{argv}: {' '.join(path)} needs a subcommand"
        name = args.pop(0)
        sub = command.commands.get(name)
        assert sub is not None, f"{argv}: `{' '.join(path)}` has no command {name!r} (has: {sorted(command.commands)})"
        command, path = sub, path + [name]
    # make_context parses and validates the options (types, choices, required) without running the command.
    return command.make_context(" ".join(path), args)


def service_env(service: dict, env: dict[str, str]) -> dict[str, str]:
    return {k: interpolate(str(v), env) for k, v in (service.get("environment") or {}).items()}


def test_anchor_merges_into_every_preflab_service(compose):
    services = compose["services"]
    assert set(PREFLAB_SERVICES) <= set(services)
    for name in PREFLAB_SERVICES:
        service = services[name]
        assert service["image"] == "preflab:latest" and service["build"] == "."
        assert "PREFLAB_DATA_DIR" in service["environment"], name
        assert "<<" not in service


@pytest.mark.parametrize("name", PREFLAB_SERVICES)
def test_service_commands_exist_in_the_cli(compose, name):
    ctx = resolve(compose["services"][name]["command"])
    assert ctx.command.callback is not None


def test_resolve_rejects_what_the_cli_would_reject():
    with pytest.raises(AssertionError, match="no command 'nope'"):
        resolve(["preflab", "nope"])
    with pytest.raises(UsageError):
        resolve(["preflab", "serve", "--no-such-option"])
    with pytest.raises(typer.BadParameter):
        resolve(["preflab", "serve", "--port", "eighty"])


def test_dockerfile_default_command_exists_and_copies_what_the_app_loads():
    text = DOCKERFILE.read_text()
    cmd = re.search(r"^CMD (\[.*\])$", text, flags=re.M)
    assert cmd, "the Dockerfile needs an exec-form CMD"
    resolve(json.loads(cmd.group(1)))
    copied = set(re.findall(r"^COPY (\S+) \1$", text, flags=re.M))
    # The code (and templates/static/migrations, found next to app/ at run time).
    assert {"preflab", "app", "trainer", "templates", "static", "migrations"} <= copied
    assert "ENV" in text and "PREFLAB_DATA_DIR=/data" in text and "VOLUME /data" in text


def test_env_vars_are_real_settings(compose):
    used = set(re.findall(r"\b(PREFLAB_[A-Z0-9_]+)", COMPOSE.read_text()))
    used |= set(re.findall(r"\b(PREFLAB_[A-Z0-9_]+)=", DOCKERFILE.read_text()))
    unknown = used - SETTING_VARS
    assert not unknown, f"not fields of app.settings.Settings (pydantic would ignore them): {sorted(unknown)}"
    for name in PREFLAB_SERVICES:
        keys = set(compose["services"][name]["environment"])
        assert {k for k in keys if k.startswith("PREFLAB_")} <= SETTING_VARS


def test_secret_is_required_and_settings_load_from_the_service_env(compose, monkeypatch):
    server = compose["services"]["server"]
    with pytest.raises(ValueError, match="PREFLAB_SECRET"):
        service_env(server, {})
    env = service_env(server, {"PREFLAB_SECRET": "s" * 40})
    for key in list(SETTING_VARS):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings = Settings(_env_file=None)
    settings.check_secret()  # not the placeholder, so the server starts outside dev mode
    assert settings.data_dir == Path("/data")
    # The default SQLite file lives on the shared data volume.
    assert settings.resolved_database_url == "sqlite:////data/preflab.db"


def test_migrate_runs_first_and_server_and_worker_wait_for_it(compose):
    services = compose["services"]
    assert services["migrate"]["command"] == ["preflab", "db", "upgrade"]
    assert services["migrate"]["restart"] == "no"
    for name in ("server", "worker"):
        depends = services[name]["depends_on"]
        assert depends["migrate"]["condition"] == "service_completed_successfully", name
    # The server need not migrate again (two processes upgrading at once can race).
    assert "--no-upgrade" in services["server"]["command"]


def test_server_and_worker_share_the_data_volume(compose):
    services = compose["services"]

    def data_mount(name: str) -> tuple[str, str]:
        target = services[name]["environment"]["PREFLAB_DATA_DIR"]
        for volume in services[name]["volumes"]:
            source, _, mount = volume.partition(":")
            if mount.split(":")[0] == target:
                return source, target
        raise AssertionError(f"{name}: PREFLAB_DATA_DIR={target} is not a mounted volume")

    mounts = {name: data_mount(name) for name in PREFLAB_SERVICES}
    assert len(set(mounts.values())) == 1, mounts
    source = mounts["server"][0]
    assert source in compose["volumes"], f"{source} should be a named volume, not a host path"


def test_server_port_and_healthcheck_match_the_app(compose, tmp_path):
    from fastapi.testclient import TestClient

    from app.main import create_app

    server = compose["services"]["server"]
    ctx = resolve(server["command"])
    assert ctx.params["host"] == "0.0.0.0", "inside a container the server must listen on all interfaces"
    container_ports = {p.rsplit(":", 1)[1] for p in server["ports"]}
    assert container_ports == {str(ctx.params["port"])}
    probe = " ".join(server["healthcheck"]["test"])
    url = re.search(r"http://127\.0\.0\.1:(\d+)(/\S*?)'", probe)
    assert url and url.group(1) == str(ctx.params["port"])
    app = create_app(Settings(dev=True, data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'db.sqlite'}"))
    with TestClient(app) as client:
        assert client.get(url.group(2)).status_code == 200


def test_postgres_is_an_optional_profile_wired_through_the_database_url(compose, monkeypatch):
    services = compose["services"]
    postgres = services["postgres"]
    assert "postgres" in postgres["profiles"], "PostgreSQL must be opt-in (a profile)"
    assert postgres["healthcheck"]["test"]
    for name, service in services.items():
        if name == "postgres" or "profiles" in service:
            continue
        dep = (service.get("depends_on") or {}).get("postgres")
        if dep is not None:
            # A default `docker compose up` (no profile) must not need the postgres service.
            assert dep.get("required") is False, f"{name} requires postgres outside its profile"
            assert dep["condition"] == "service_healthy"
    assert "postgres" in services["migrate"]["depends_on"], "migrate must wait for PostgreSQL when it runs"

    # The URL the file's header tells operators to use matches the postgres service...
    documented = re.search(r"PREFLAB_DATABASE_URL=(postgresql\S+)", COMPOSE.read_text())
    assert documented, "docker-compose.yml should show the PostgreSQL URL to use"
    url = make_url(documented.group(1))
    pg_env = postgres["environment"]
    assert url.get_backend_name() == "postgresql" and url.get_driver_name() == "psycopg"
    assert (url.host, url.port or 5432) == ("postgres", 5432)
    assert (url.username, url.password, url.database) == (
        pg_env["POSTGRES_USER"], pg_env["POSTGRES_PASSWORD"], pg_env["POSTGRES_DB"]
    )
    # ...and reaches every preflab service's settings through PREFLAB_DATABASE_URL.
    for name in PREFLAB_SERVICES:
        env = service_env(services[name], {"PREFLAB_SECRET": "s" * 40, "PREFLAB_DATABASE_URL": str(documented.group(1))})
        for key in list(SETTING_VARS):
            monkeypatch.delenv(key, raising=False)
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        assert Settings(_env_file=None).resolved_database_url == documented.group(1), name
