"""Which env ids preflab trains: the Gymnasium MuJoCo envs.

``env_problem`` is the one check of an env id: for every command that takes ``--env``
and for an experiment's ``env_id`` in the API. It imports nothing (the server never
imports Gymnasium); ``MUJOCO_ENV_IDS`` is the list of the Gymnasium release preflab
installs, and a test holds it equal to Gymnasium's own registry.
"""

from __future__ import annotations

import difflib

MUJOCO_ENTRY_POINTS = "gymnasium.envs.mujoco."

_NAMES = (
    "Ant", "HalfCheetah", "Hopper", "Humanoid", "HumanoidStandup", "InvertedDoublePendulum",
    "InvertedPendulum", "Pusher", "Reacher", "Swimmer", "Walker2d",
)  # fmt: skip
# Every registered Gymnasium MuJoCo env id (the clips are MuJoCo renders and the
# policies act on flat Box spaces); v4 reads the same models as v5 with older defaults.
MUJOCO_ENV_IDS: tuple[str, ...] = tuple(sorted(f"{name}-v{v}" for name in _NAMES for v in (4, 5)))


def newest_mujoco_env_ids() -> list[str]:
    """The newest version of each MuJoCo env (``Ant-v5``, ``Hopper-v5``, ...)."""
    newest: dict[str, str] = {}
    for env_id in MUJOCO_ENV_IDS:
        name, version = env_id.rsplit("-v", 1)
        if name not in newest or int(version) > int(newest[name].rsplit("-v", 1)[1]):
            newest[name] = env_id
    return sorted(newest.values())


def env_problem(env_id: str) -> str | None:
    """Why ``env_id`` is not an env preflab can train, in words (None: it is one).

    An id close to a known one gets that one as a suggestion; every message lists the
    newest version of each MuJoCo env.
    """
    if env_id in MUJOCO_ENV_IDS:
        return None
    known = "preflab trains the Gymnasium MuJoCo envs: " + ", ".join(newest_mujoco_env_ids())
    shown = env_id if len(env_id) <= 60 else env_id[:60] + "…"
    near = difflib.get_close_matches(env_id, MUJOCO_ENV_IDS, n=1, cutoff=0.6)
    if not near:
        near = [k for k in newest_mujoco_env_ids() if k.split("-")[0].lower() == env_id.split("-")[0].lower()]
    if near:  # a typo or another version of a MuJoCo env
        return f"unknown gymnasium env id {shown!r} (did you mean {near[0]!r}?); {known}"
    return f"{shown!r} is not a MuJoCo env; {known}"
