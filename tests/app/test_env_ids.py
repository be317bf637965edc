"""The env ids preflab accepts (app.contract.envs, which the server reads without
importing Gymnasium) are exactly Gymnasium's registered MuJoCo envs."""

from __future__ import annotations

from gymnasium.envs.registration import registry

from app.contract.envs import MUJOCO_ENTRY_POINTS, MUJOCO_ENV_IDS, env_problem


def test_the_accepted_env_ids_are_gymnasiums_mujoco_envs():
    def is_mujoco(spec) -> bool:
        entry = spec.entry_point
        module = entry if isinstance(entry, str) else getattr(entry, "__module__", "")
        return str(module).startswith(MUJOCO_ENTRY_POINTS)

    registered = sorted(env_id for env_id, spec in registry.items() if is_mujoco(spec))
    assert list(MUJOCO_ENV_IDS) == registered, "update app/contract/envs.py to the installed Gymnasium"
    assert all(env_problem(env_id) is None for env_id in registered)
    assert env_problem("CartPole-v1") is not None and "CartPole-v1" in registry
