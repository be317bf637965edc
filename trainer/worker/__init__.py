"""The trainer worker: the learning loop (``trainer.run.Run``) run for one experiment of
the database, the labels coming from its labellers.

The worker is three things around the loop, which it runs unchanged with the
experiment's resolved settings (``app.contract.settings.resolve``):

- **the lease**: one worker at a time per experiment (``worker_state``), renewed by a
  heartbeat thread that also publishes the worker's phase and progress;
- **the database label source** (``LabelSource``): a round's segments become MP4 clips
  and clip rows, the round's pairs (chosen as the in-process run chooses them) become
  comparison rows, and the round waits until its labels arrive (or the timeout, with at
  least ``min_labels``), topping the queue up from the round's clips meanwhile;
- **the database events** (``RunEvents``): each finished round's metrics and round rows
  for the dashboard, and at the end the policy to ship (``best_policy.json``).

The experiment's directory is an ordinary run directory (``<data>/experiments/<id>``:
config.json, state.json, metrics.csv, labels.csv, checkpoints/round_NNN), so a worker
killed at any point continues from its last complete round, and its round's clips,
pairs and labels are reused (the clips and segments by key, the labels by id cursor).

The package, one job a module: ``experiment`` (``ExperimentWorker``, which puts the
others together and runs the loop), ``lease`` (the lease and its heartbeat),
``progress`` (the phase, the metric rows, the stages' wall time), ``publish`` (a
policy's segments, clips and round rows), ``pairs`` (the queue of pairs: publish, top-up
room, retire), ``labels`` (the database label source), ``events`` (the database
events), ``errors`` (why a worker stops) and ``paths`` (writing an experiment's files where
``app.contract.layout`` says they go).
"""

from trainer.worker.errors import DiskFullError, LostLeaseError, WorkerLockedError, WorkerStopped, disk_full_cause
from trainer.worker.experiment import ExperimentWorker

__all__ = [
    "DiskFullError",
    "ExperimentWorker",
    "LostLeaseError",
    "WorkerLockedError",
    "WorkerStopped",
    "disk_full_cause",
]
