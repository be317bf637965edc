"""``preflab keys``: the labelling page's key map (``app/contract/keys.py``) in the docs."""

from __future__ import annotations

from pathlib import Path

import typer

from preflab.commands._common import fail, write_generated

keys_app = typer.Typer(help="The labelling page's keyboard map.", no_args_is_help=True)
DOC = Path(__file__).resolve().parents[2] / "docs" / "labelling.md"


def register(app: typer.Typer) -> None:
    app.add_typer(keys_app, name="keys")


@keys_app.command("docs")
def docs(
    out: Path = typer.Option(DOC, "--out", help="The page whose key table to write (between its markers)."),
    check: bool = typer.Option(False, "--check", help="Exit 1 if the table differs from what would be written."),
) -> None:
    """Write the key table of docs/labelling.md from the key map."""
    from app.contract.keys import with_docs_table

    try:
        text = with_docs_table(out.read_text())
    except (OSError, ValueError) as exc:
        fail(f"{out}: {exc}")
    write_generated(out, text, check=check, command="preflab keys docs")
