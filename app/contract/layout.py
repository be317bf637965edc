"""The data dir's layout: where an experiment's files are, for the worker that writes them
and the commands and pages that read them (importable without torch).

::

    <data dir>/
      experiments/<id>/                 the worker's run directory of experiment <id>
        state.json                      the last finished round (resume point)
        checkpoints/round_<r:03d>/      round r's policy (round 0: the BC clone)
        segments/policy_<p:03d>/        policy p's clip segments (labelled in round p + 1)
        best_policy.json                the policy the experiment ships, and why
        label_latency.csv               per label: when it landed, when a reward fit first used it
      clips/<id>/r<p:03d>_<i:03d>.mp4   the clips, by path relative to the data dir (the
                                        database's ``clip.video_path``)
"""

from __future__ import annotations

from pathlib import Path

STATE_FILE = "state.json"
BEST_POLICY_FILE = "best_policy.json"
"""The policy an experiment ships, and why (written by the worker when it finishes)."""
LABEL_LATENCY_FILE = "label_latency.csv"
"""Per label: the round, when it landed, when the first reward fit using it ran, the wait
in seconds (appended by the worker as each round's labels are frozen; a resumed round's
labels appear again, and the last row of a label id counts)."""
PICK_METHOD = "learned reward PPO trains on, over whole deterministic episodes"
"""How the worker picks the policy it ships (said in ``best_policy.json`` and by ``preflab policy``)."""


def experiment_dir(data_dir: Path | str, experiment_id: int) -> Path:
    """One experiment's run directory: ``<data>/experiments/<id>``."""
    return Path(data_dir).resolve() / "experiments" / str(experiment_id)


def round_policy_dir(root: Path, r: int) -> Path:
    """Round r's policy directory under an experiment directory (policy 0 is the BC clone)."""
    return root / "checkpoints" / f"round_{r:03d}"


def segments_dir(root: Path, p: int) -> Path:
    """Policy p's clip segments under an experiment directory."""
    return root / "segments" / f"policy_{p:03d}"


def clip_rel(experiment_id: int, p: int, i: int) -> str:
    """Clip i of policy p, relative to the data dir (what the database stores)."""
    return f"clips/{experiment_id}/r{p:03d}_{i:03d}.mp4"
