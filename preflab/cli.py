"""The ``preflab`` command: gathers the command groups from ``preflab.commands``.

Command modules must not import torch, MuJoCo or the FastAPI app at module level:
they import what they need inside the command function.
"""

from __future__ import annotations

import importlib
import pkgutil

import typer

import preflab.commands

app = typer.Typer(
    name="preflab",
    help="Teach a MuJoCo agent from human preferences (BC + preference learning + PPO).",
    no_args_is_help=True,
    add_completion=False,
)


def _register_commands() -> None:
    # Every module in preflab/commands exposes ``register(app)``; adding a command is
    # adding a file, so independent command groups never edit the same module.
    for info in sorted(pkgutil.iter_modules(preflab.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"preflab.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(app)


_register_commands()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
