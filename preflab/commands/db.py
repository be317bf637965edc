"""``preflab db``: schema migrations."""

from __future__ import annotations

import typer

from preflab.commands._common import safe_url


def register(app: typer.Typer) -> None:
    db = typer.Typer(help="Database schema: apply and create migrations.", no_args_is_help=True)
    app.add_typer(db, name="db")

    @db.command("upgrade")
    def upgrade(revision: str = typer.Argument("head", help="Target revision.")) -> None:
        """Create or upgrade the schema (SQLite file or PostgreSQL from PREFLAB_DATABASE_URL)."""
        from app.db import upgrade as do_upgrade
        from app.settings import get_settings

        url = get_settings().resolved_database_url
        try:
            do_upgrade(url, revision)
        except Exception as exc:  # connection refused, bad URL, ...: say what to check
            typer.secho(f"Could not upgrade {safe_url(url)}: {exc}", fg="red", err=True)
            typer.echo("Check PREFLAB_DATABASE_URL and that the database server is running.", err=True)
            raise typer.Exit(1) from exc
        typer.echo(f"Database at {safe_url(url)} is at revision {revision}.")

    @db.command("revision")
    def revision(message: str = typer.Option(..., "-m", "--message", help="What changed.")) -> None:
        """Autogenerate a migration from the difference between app/models.py and the database."""
        from alembic import command

        from app.db import alembic_config
        from app.settings import get_settings

        command.revision(alembic_config(get_settings().resolved_database_url), message=message, autogenerate=True)
