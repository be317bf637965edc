"""Small helpers shared by the operator commands: database access with clear errors, the
API's own checks of names, env ids and settings, KEY=VALUE options."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Collection, Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, NoReturn

import typer

NO_DATABASE_HINT = (
    "run `preflab up` (everything, locally) or `preflab db upgrade` to create it, or point "
    "PREFLAB_DATA_DIR / PREFLAB_DATABASE_URL at the one you meant"
)


def safe_url(url: str) -> str:
    """``url`` without its password, for messages."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - any unparsable URL is shown the same way
        return "<invalid database URL>"


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL (None: not SQLite, in memory, or a ``file:`` URI)."""
    if not url.startswith("sqlite"):
        return None
    from sqlalchemy.engine import make_url

    name = make_url(url).database
    if not name or name == ":memory:" or name.startswith("file:"):
        return None
    return Path(name)


def _sqlite_has_schema(path: Path) -> bool:
    """Whether the SQLite file holds a migrated preflab schema; opened read-only, so
    looking changes nothing (no journal mode set, no file created)."""
    import sqlite3

    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error:
        return False
    try:
        found = conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'alembic_version'").fetchone()
    except sqlite3.Error:  # not a database file at all
        return False
    finally:
        conn.close()
    return found is not None


def require_database(url: str) -> None:
    """Exit 1 with a message, creating nothing, unless ``url`` holds a preflab database.

    A SQLite file is looked at read-only and must exist with its schema; on PostgreSQL,
    the schema (Alembic's ``alembic_version`` table) must be there; a server that cannot
    be reached raises SQLAlchemy's OperationalError (``database()`` turns it into words).
    """
    path = sqlite_path(url)
    if path is not None:
        if not path.is_file():
            fail(f"No preflab database at {path}; {NO_DATABASE_HINT}.")
        if not _sqlite_has_schema(path):
            fail(f"{path} holds no preflab database (no schema); {NO_DATABASE_HINT}.")
        return
    if url.startswith("sqlite"):
        return  # in memory: nothing to find
    from sqlalchemy import create_engine, inspect

    engine = create_engine(url)
    try:
        has_schema = inspect(engine).has_table("alembic_version")
    finally:
        engine.dispose()
    if not has_schema:
        fail(f"No preflab database at {safe_url(url)} (the database has no preflab schema); {NO_DATABASE_HINT}.")


@contextmanager
def database() -> Iterator[Any]:
    """The configured Database, once ``require_database`` found it; a missing server
    or schema becomes a message, not a traceback (and no empty database is created)."""
    from sqlalchemy.exc import OperationalError, ProgrammingError

    from app.db import Database
    from app.settings import get_settings

    url = get_settings().resolved_database_url
    try:
        require_database(url)
    except (OperationalError, ProgrammingError) as exc:
        _database_error(exc, url)
    db = Database()
    try:
        yield db
    except (OperationalError, ProgrammingError) as exc:
        _database_error(exc, url)
    finally:
        db.dispose()


def _database_error(exc: Exception, url: str) -> None:
    orig = getattr(exc, "orig", None)  # a SQLAlchemy DBAPIError wraps the driver's own error
    text = str(orig) if orig else str(exc)
    typer.secho(f"Database error: {text.splitlines()[0]}", fg="red", err=True)
    if "database" in text and "does not exist" in text:
        typer.echo(f"Create the database {safe_url(url)} (e.g. createdb), then run `preflab db upgrade`.", err=True)
    elif "no such table" in text or "does not exist" in text:
        typer.echo("The schema is missing or old: run `preflab db upgrade` first.", err=True)
    else:
        typer.echo("Check PREFLAB_DATABASE_URL and that the database server is running.", err=True)
    raise typer.Exit(1) from exc


def server_url(base_url: str | None) -> str:
    """The server's address for links the operator sends: ``base_url``, else
    http://PREFLAB_HOST:PREFLAB_PORT (a wildcard host read as 127.0.0.1)."""
    if base_url:
        return base_url.rstrip("/")
    from app.settings import get_settings

    s = get_settings()
    host = "127.0.0.1" if s.host in ("0.0.0.0", "::", "") else s.host
    return f"http://{host}:{s.port}"


def fail(message: str, code: int = 1) -> NoReturn:
    typer.secho(message, fg="red", err=True)
    raise typer.Exit(code)


def write_generated(out: Path, text: str, *, check: bool, command: str) -> None:
    """Write a generated doc, or with ``check`` exit 1 if ``out`` differs from ``text``
    (saying to run ``command``)."""
    if check:
        if not out.exists() or out.read_text() != text:
            fail(f"{out} is out of date; run `{command}`.")
        return
    out.write_text(text)
    typer.echo(f"wrote {out}")


def check_env(env_id: str, option: str = "--env") -> None:
    """Exit 2 naming ``option`` unless ``env_id`` is an env preflab trains
    (``app.contract.envs.env_problem``, the one check of an env id)."""
    from app.contract.envs import env_problem

    if problem := env_problem(env_id):
        fail(f"{option}: {problem}", code=2)


def default_demos(env_id: str) -> Path:
    """``env_id``'s default demo file (``trainer.demos.bundled_demos_path``), with a
    progress bar while it is collected from the bundled expert, where the env's demos are
    made at first use (Humanoid-v5's, about a minute); raises FileNotFoundError (saying
    what to do) when the env has none."""
    from trainer.demos import bundled_demos_path

    with ExitStack() as stack:
        bar: list[Any] = []  # opened by the first episode, if any is collected
        shown = [0]

        def progress(kept: int, tried: int, wanted: int) -> None:
            if not bar:
                typer.echo(f"{env_id}'s demos are made at first use: {wanted} episodes of the bundled expert")
                label = f"collecting {env_id} demos"
                bar.append(stack.enter_context(typer.progressbar(length=wanted, label=label, file=sys.stderr)))
            bar[0].update(kept - shown[0])
            shown[0] = kept

        path = bundled_demos_path(env_id, progress=progress)
    if bar:
        typer.echo(f"kept in {path}")
    return path


def api_fields(model: type, options: dict[str, str], **fields: Any) -> Any:
    """``fields`` checked as the REST API checks a request body, else exit 2 naming the option.

    First the strict-JSON check the server runs on every body (``app.input_guard``: no
    lone surrogate, which is what undecodable bytes on a command line become, no NaN or
    infinity, no deep nesting), then the API's own pydantic model ``model``
    (``app.api.schemas``: lengths, no control characters, ...). ``options`` names the
    command-line option of each field, for the message. Returns the model.
    """
    from pydantic import ValidationError

    from app.input_guard import body_problem

    for field, value in fields.items():
        if problem := body_problem(json.dumps({field: value}).encode()):
            fail(f"{options.get(field, field)} is refused: {problem}.", code=2)
    try:
        return model(**fields)
    except ValidationError as exc:
        fail("; ".join(_field_error(err, options) for err in exc.errors(include_url=False)), code=2)


def _field_error(err: Any, options: dict[str, str]) -> str:
    field = ".".join(str(p) for p in err["loc"])
    where = options.get(field, field)
    value = err.get("input")
    shown = value if not isinstance(value, str) or len(value) <= 60 else value[:60] + "…"
    if err["type"] == "string_pattern_mismatch" and isinstance(value, str):
        bad = next(((i, c) for i, c in enumerate(value) if ord(c) < 0x20), None)
        if bad is not None:
            return f"{where} {shown!r} is refused: it holds the control character {bad[1]!r} (at {bad[0]}), which the API does not allow here"
    return f"{where} {shown!r} is refused: {err['msg']}"


def exit_if_disk_full(exc: BaseException, directory: object, again: str) -> None:
    """A full disk (ENOSPC/EDQUOT anywhere in ``exc``'s chain) becomes a message saying
    what to do and exit 1; anything else returns so the caller can re-raise it."""
    import errno

    full = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in full:
            where = cur.filename or directory
            fail(
                f"The disk is full (no space left writing {where}). Nothing complete was lost: "
                f"checkpoints are written to a temporary name and renamed. Free space on the disk "
                f"holding {directory}, then {again}."
            )
        cur = cur.__cause__ or cur.__context__


def json_value(key: str, raw: str) -> Any:
    """VALUE read as JSON (numbers, lists, objects, true/null), else the text as it is."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def number(key: str, raw: str) -> float:
    """VALUE as a float; ValueError saying it is not a number otherwise."""
    try:
        return float(raw)
    except ValueError:
        raise ValueError(f"{raw!r} is not a number") from None


def parse_key_values(
    items: Iterable[str],
    option: str,
    *,
    example: str = "",
    keys: Collection[str] | None = None,
    value: Callable[[str, str], Any] = json_value,
    dashes: bool = False,
    empty_key: bool = False,
) -> dict[str, Any]:
    """Repeated ``KEY=VALUE`` options (``--param``, ``--teacher-param``, ``--set``) as a dict.

    KEY is stripped (with ``dashes``, its '-' read as '_', so a field can be spelt like an
    option); VALUE is everything after the first '=', turned into the value by
    ``value(key, raw)``; a later item overrides an earlier one. Bad input is a
    ``typer.BadParameter`` on ``option`` that says what was wrong: without ``keys``, an item
    with no '=' (or an empty KEY, unless ``empty_key`` lets the caller judge it) is told it is
    not KEY=VALUE, with ``example``; with ``keys``, such an item and an unknown KEY are told
    the keys there are. A ``ValueError`` from ``value`` is the message for a bad VALUE.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if dashes:
            key = key.replace("-", "_")
        if keys is not None:
            if not sep or key not in keys:
                known = ", ".join(sorted(keys))
                raise typer.BadParameter(f"{item!r}: expected KEY=VALUE with KEY one of {known}", param_hint=option)
        elif not sep or not (key or empty_key):
            raise typer.BadParameter(f"{item!r} is not KEY=VALUE (e.g. {example})", param_hint=option)
        try:
            out[key] = value(key, raw)
        except ValueError as exc:
            raise typer.BadParameter(f"{item!r}: {exc}", param_hint=option) from None
    return out
