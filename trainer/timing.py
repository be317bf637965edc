"""Wall-clock timing of a block, summed per key: the loop's ``seconds_<stage>`` columns
(``trainer.run``) and the worker's (``trainer.worker.progress``)."""

from __future__ import annotations

import time
from collections.abc import Hashable, Iterator, MutableMapping
from contextlib import contextmanager
from typing import TypeVar

K = TypeVar("K", bound=Hashable)


@contextmanager
def timed(totals: MutableMapping[K, float], key: K) -> Iterator[None]:
    """Add the block's wall time (seconds) to ``totals[key]``, also when it raises."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        totals[key] = totals.get(key, 0.0) + time.perf_counter() - t0
