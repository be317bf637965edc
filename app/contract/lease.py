"""The timing of a worker's lease of an experiment, shared by the worker (which renews
it), the status API and dashboard (which call a silent worker stale) and ``preflab up``
(which starts a worker once the old one has gone quiet)."""

from __future__ import annotations

STALE_AFTER_S = 60.0
"""A worker heartbeat older than this means the worker is stuck, dead or cut off; a
lease lasts this long from each renewal."""

WORKER_HEARTBEAT_S = 5.0
"""How often a worker renews its lease."""

SILENT_BEATS = 3
SILENT_HOLDER_S = SILENT_BEATS * WORKER_HEARTBEAT_S
"""A lease whose holder has not beaten for three of its heartbeats is a stopped worker's:
a new worker waits for the lease to end instead of refusing, and ``preflab up`` starts one."""
