"""How fast study links may make new participants: per client address and per study.

Each key (an address, a study) may make ``limit`` participants in any 60 seconds; the
next is refused with how long to wait. Only new participants count: a participant who
comes back is not limited. The windows live in this server process's memory, so with N
processes the effective limit is up to N times the setting, and a restart forgets them.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from fastapi import FastAPI

WINDOW_S = 60.0


class SlidingWindow:
    """At most ``limit`` events per key in any ``WINDOW_S`` seconds."""

    def __init__(self, limit: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.limit = limit
        self.clock = clock
        self._events: dict[str, deque[float]] = {}

    def wait_s(self, key: str) -> float:
        """Seconds until ``key`` may have another event (0: now). Call with the lock held."""
        now = self.clock()
        events = self._events.get(key)
        if events is None:
            return 0.0
        while events and events[0] <= now - WINDOW_S:
            events.popleft()
        if not events:
            del self._events[key]  # the map holds only keys seen in the last minute
            return 0.0
        return 0.0 if len(events) < self.limit else events[0] + WINDOW_S - now

    def record(self, key: str) -> None:
        self._events.setdefault(key, deque()).append(self.clock())


class JoinLimiter:
    """The two limits together: a join is refused when either is reached."""

    def __init__(self, per_ip: int, per_study: int, clock: Callable[[], float] = time.monotonic) -> None:
        self._by_ip = SlidingWindow(per_ip, clock)
        self._by_study = SlidingWindow(per_study, clock)
        self._lock = threading.Lock()

    def admit(self, client: str, study_id: int) -> tuple[float, str]:
        """(0, "") and the join is counted, or (seconds to wait, which limit) and it is not."""
        study_key = str(study_id)
        with self._lock:
            ip_wait = self._by_ip.wait_s(client)
            if ip_wait > 0:
                return ip_wait, "address"
            study_wait = self._by_study.wait_s(study_key)
            if study_wait > 0:
                return study_wait, "study"
            self._by_ip.record(client)
            self._by_study.record(study_key)
            return 0.0, ""


_made = threading.Lock()


def limiter_for(app: FastAPI) -> JoinLimiter:
    """The app's limiter, made on first use from its settings."""
    with _made:
        limiter = getattr(app.state, "study_joins", None)
        if limiter is None:
            settings = app.state.settings
            limiter = JoinLimiter(settings.study_joins_per_minute_per_ip, settings.study_joins_per_minute_per_study)
            app.state.study_joins = limiter
        return limiter
