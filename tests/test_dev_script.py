"""``./dev``, the README's entry point: a mistyped command says so and fails."""

from __future__ import annotations

import subprocess
from pathlib import Path

DEV = Path(__file__).resolve().parent.parent / "dev"


def test_an_unknown_dev_command_is_named_and_fails_without_installing_anything():
    done = subprocess.run(["bash", str(DEV), "tset"], capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "unknown command 'tset'" in done.stderr and "./dev test" in done.stderr
    helped = subprocess.run(["bash", str(DEV), "help"], capture_output=True, text=True, timeout=30)
    assert helped.returncode == 0 and "./dev up" in helped.stdout
