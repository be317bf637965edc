"""Which env ids preflab trains: the Gymnasium MuJoCo envs.

``env_problem`` is the one check of an env id, for every command that takes ``--env``
and for an experiment's ``env_id``. Importing this module costs nothing; calling
``env_problem`` imports Gymnasium (and numpy) to read its registry, not MuJoCo.
"""

from __future__ import annotations

import difflib
from typing import Any

MUJOCO_ENTRY_POINTS = "gymnasium.envs.mujoco."


def _is_mujoco(spec: Any) -> bool:
    entry = spec.entry_point
    module = entry if isinstance(entry, str) else getattr(entry, "__module__", "")
    return str(module).startswith(MUJOCO_ENTRY_POINTS)


def mujoco_env_ids() -> list[str]:
    """Every registered Gymnasium MuJoCo env id (all versions), sorted."""
    from gymnasium.envs.registration import registry

    return sorted(env_id for env_id, spec in registry.items() if _is_mujoco(spec))


def newest_mujoco_env_ids() -> list[str]:
    """The newest version of each Gymnasium MuJoCo env (``Ant-v5``, ``Hopper-v5``, ...)."""
    from gymnasium.envs.registration import registry

    newest: dict[str, tuple[int, str]] = {}
    for env_id in mujoco_env_ids():
        spec = registry[env_id]
        version = spec.version if spec.version is not None else -1
        if spec.name not in newest or version > newest[spec.name][0]:
            newest[spec.name] = (version, env_id)
    return sorted(env_id for _, env_id in newest.values())


def env_problem(env_id: str) -> str | None:
    """Why ``env_id`` is not an env preflab can train, in words (None: it is one).

    The id must name a registered Gymnasium MuJoCo env (the clips are MuJoCo renders and
    the policies act on flat Box spaces). An unknown id gets the nearest known one as a
    suggestion; every message lists the newest version of each MuJoCo env.
    """
    from gymnasium.envs.registration import registry

    known = "preflab trains the Gymnasium MuJoCo envs: " + ", ".join(newest_mujoco_env_ids())
    shown = env_id if len(env_id) <= 60 else env_id[:60] + "…"
    spec = registry.get(env_id)
    if spec is None:
        near = difflib.get_close_matches(env_id, mujoco_env_ids(), n=1, cutoff=0.6)
        if not near:
            near = [k for k in newest_mujoco_env_ids() if k.split("-")[0].lower() == env_id.split("-")[0].lower()]
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        return f"unknown gymnasium env id {shown!r}{hint}; {known}"
    if not _is_mujoco(spec):
        return f"{shown!r} is not a MuJoCo env; {known}"
    return None
