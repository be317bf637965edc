"""The grid's cell processes: ``python -m trainer.bench run-cell|run-product-cell|run-baseline-cell DIR``
runs the cell described by ``DIR/cell.json`` (``trainer.bench.cell_task`` starts them)."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

from app.contract.settings import LearningSettings
from trainer.bench.cell_task import PARENT_ENV
from trainer.bench.timing import SPEED_FILE, sample_speed


def _exit_with_parent() -> None:
    """Make this cell's process end when the ``bench paper`` that started it does, however
    it ends (SIGKILL, a closed terminal): on Linux the kernel then sends it SIGTERM
    (``PR_SET_PDEATHSIG``). Without it an orphaned cell ran on, holding a core and writing
    its run directory, while the grid was started again beside it."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(parent):  # the parent died before the call above
        raise SystemExit("the `preflab bench paper` that started this cell has ended; not running it")


def _run_cell_main(directory: Path) -> int:
    """Entry point of one run cell's subprocess: the run described by ``cell.json``."""
    from trainer.run import run

    _exit_with_parent()
    sample_speed(directory / SPEED_FILE)

    settings = json.loads((directory / "cell.json").read_text())
    config = LearningSettings(**settings["config"])
    run(config, directory, log=lambda line: print(line, flush=True))
    return 0


def _run_product_cell_main(directory: Path) -> int:
    """Entry point of one product-path cell's subprocess (``trainer.bench.product_cell``)."""
    from trainer.bench.product_cell import run_product_cell

    _exit_with_parent()
    sample_speed(directory / SPEED_FILE)
    return run_product_cell(directory, json.loads((directory / "cell.json").read_text()))


def _run_baseline_cell_main(directory: Path) -> int:
    """Entry point of one plain SB3 PPO cell's subprocess (``trainer.bench.baseline_ppo``)."""
    from trainer.bench.baseline_ppo import BaselineConfig, BaselineRun

    _exit_with_parent()
    sample_speed(directory / SPEED_FILE)
    settings = json.loads((directory / "cell.json").read_text())
    BaselineRun(BaselineConfig(**settings["config"]), directory, log=lambda line: print(line, flush=True)).run()
    return 0


_CELL_MAINS = {
    "run-cell": _run_cell_main,
    "run-product-cell": _run_product_cell_main,
    "run-baseline-cell": _run_baseline_cell_main,
}


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[1] in _CELL_MAINS:
        return _CELL_MAINS[argv[1]](Path(argv[2]))
    print(f"usage: python -m trainer.bench {'|'.join(_CELL_MAINS)} DIR", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
