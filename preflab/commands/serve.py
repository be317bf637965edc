"""``preflab serve``: the labelling server (uvicorn running ``app.main:app_factory``)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve(
        host: str = typer.Option(None, help="Listen address (default PREFLAB_HOST, 127.0.0.1)."),
        port: int = typer.Option(None, help="Port (default PREFLAB_PORT, 8000)."),
        workers: int = typer.Option(1, min=1, help="Server processes. One is plenty on SQLite."),
        upgrade: bool = typer.Option(True, help="Apply database migrations first (safe to repeat)."),
        log_level: str = typer.Option("info", help="uvicorn log level."),
        keep_alive: float = typer.Option(
            None,
            min=0.1,
            help="Seconds an idle HTTP connection stays open (default PREFLAB_KEEP_ALIVE_S, 5). "
            "Behind a reverse proxy that reuses connections, make it longer than the proxy's own idle timeout.",
        ),
    ) -> None:
        """Serve the labelling pages and the REST API (/docs) from the configured database."""
        from app.settings import InsecureSettingsError, get_settings

        settings = get_settings()
        try:
            settings.check_secret()
        except InsecureSettingsError as exc:
            typer.secho(str(exc), fg="red", err=True)
            raise typer.Exit(2) from exc
        if not upgrade:  # the server would otherwise create an empty database file and fail on it
            from sqlalchemy.exc import SQLAlchemyError

            from preflab.commands._common import fail, require_database

            try:
                require_database(settings.resolved_database_url)
            except SQLAlchemyError as exc:
                fail(
                    f"Could not open the database: {exc}\nCheck PREFLAB_DATABASE_URL and that the database server is running."
                )
        if upgrade:
            from app.db import upgrade as do_upgrade

            try:
                do_upgrade(settings.resolved_database_url)
            except Exception as exc:  # unreachable server, bad URL: say what to check
                typer.secho(f"Could not prepare the database: {exc}", fg="red", err=True)
                typer.echo("Check PREFLAB_DATABASE_URL and that the database server is running.", err=True)
                raise typer.Exit(1) from exc
        from app.server import run

        settings.data_dir.mkdir(parents=True, exist_ok=True)
        host = host or settings.host
        port = port or settings.port
        typer.echo(f"preflab on http://{host}:{port}  (API docs at /docs, data in {settings.data_dir})")
        # uvicorn, with deadlines for clients that never finish a request (app/server.py).
        run(host, port, workers=workers, log_level=log_level, keep_alive_s=keep_alive)
