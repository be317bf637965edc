"""An experiment's settings as the server reads them: its stored ``config`` over its env's
preset, resolved and validated by the one settings model (app/contract/settings.py)."""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any

from app.contract.settings import LearningSettings, SettingsError, resolve
from app.models import Experiment


def experiment_settings(experiment: Experiment) -> LearningSettings:
    """The experiment's resolved settings; a config stored before a setting was retired
    (it no longer validates) reads as its env's defaults."""
    return settings_for(experiment.env_id, experiment.config)


def settings_for(env_id: str, config: dict[str, Any] | None) -> LearningSettings:
    """``experiment_settings`` from an experiment's columns (a query that read them)."""
    return _resolved(env_id, json.dumps(config or {}, sort_keys=True))


@lru_cache(maxsize=256)
def _resolved(env_id: str, config: str) -> LearningSettings:
    # Cached: the queue asks on every claim, and resolving validates every setting.
    try:
        return resolve(env_id, json.loads(config))
    except SettingsError:
        return resolve(env_id, {})
