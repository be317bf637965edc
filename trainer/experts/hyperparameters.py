"""What an expert training run is: the algorithm, its settings per env, and the run's own
settings, as one validated object (:class:`ExpertConfig`).

The algorithm's settings are SB3's constructor arguments (plus ``action_noise_std`` for
TD3), typed per algorithm (:class:`PPOSettings`, :class:`SACSettings`,
:class:`TD3Settings`) so that an override from ``--param KEY=VALUE`` is refused with a
message naming the key before anything trains. A run records the settings it was given
(the env's defaults, then the overrides), not every field: ``expert.json`` and
``train_state.json`` hold that dict. Kept free of torch and SB3 at import time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

ALGOS = ("ppo", "sac", "td3")
OFF_POLICY = frozenset({"sac", "td3"})
# The algorithm `preflab expert train` uses when --algo is not given. Humanoid: PPO
# needs tens of millions of steps (zoo/SB3 report ~700 at 1M), SAC reaches ~6,000 at 2M.
DEFAULT_ALGO: dict[str, str] = {"Humanoid-v5": "sac"}

# PPO settings per env. For Hopper, SB3's defaults (64x64 tanh nets, 2048-step rollouts,
# 10 epochs, gamma 0.99) with VecNormalize learn to hop; rl-baselines3-zoo's tuned entry
# (gamma 0.999, 256x256, log_std -2) sat in the "stand still for 1000 steps" optimum
# (return ~1,030 deterministic) after 500k steps here, see docs/benchmarks-render.md.
_HOPPER_PPO: dict[str, Any] = {
    "n_steps": 2048,
    "batch_size": 64,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {},
}
# Anything else starts from SB3's MuJoCo-style defaults; pass ``hyperparams`` to tune.
_DEFAULT_PPO: dict[str, Any] = {
    "n_steps": 2048,
    "batch_size": 64,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
    "policy_kwargs": {"net_arch": [256, 256], "activation_fn": "tanh"},
}
# SAC on MuJoCo: rl-baselines3-zoo's hyperparams/sac.yml "mujoco-defaults" entry, which
# its Humanoid-v3 entry uses (with n_timesteps 2e6): SB3's SAC defaults with
# learning_starts 10000, no observation or reward normalisation. Written out in full so
# that expert.json records every value.
_MUJOCO_SAC: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 1_000_000,
    "learning_starts": 10_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
    "target_update_interval": 1,
    "policy_kwargs": {"net_arch": [256, 256]},
}
# TD3 on MuJoCo: rl-baselines3-zoo's hyperparams/td3.yml "mujoco-defaults" (Humanoid
# shares it, n_timesteps 2e6): Gaussian action noise 0.1, lr 1e-3, batch 256, 400x300
# nets, one gradient step per env step, learning_starts 10000; the rest SB3's TD3
# defaults (buffer 1e6, tau 0.005, gamma 0.99, policy delay 2, target noise 0.2 clip 0.5).
# ``action_noise_std`` is preflab's key for the NormalActionNoise sigma (actions in [-1, 1]).
_MUJOCO_TD3: dict[str, Any] = {
    "learning_rate": 1e-3,
    "buffer_size": 1_000_000,
    "learning_starts": 10_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_delay": 2,
    "target_policy_noise": 0.2,
    "target_noise_clip": 0.5,
    "action_noise_std": 0.1,
    "policy_kwargs": {"net_arch": [400, 300]},
}
PPO_HYPERPARAMS: dict[str, dict[str, Any]] = {"Hopper-v5": _HOPPER_PPO}
HYPERPARAMS: dict[str, dict[str, dict[str, Any]]] = {"ppo": PPO_HYPERPARAMS, "sac": {}, "td3": {}}
_ALGO_DEFAULTS: dict[str, dict[str, Any]] = {"ppo": _DEFAULT_PPO, "sac": _MUJOCO_SAC, "td3": _MUJOCO_TD3}
# Settings that are preflab's, not the SB3 constructor's.
PREFLAB_KEYS: dict[str, set[str]] = {"ppo": set(), "sac": set(), "td3": {"action_noise_std"}}


class ExpertSettingsError(ValueError):
    """A setting of an expert run that cannot be used; the message names it and why."""


def default_algo(env_id: str) -> str:
    """The algorithm ``train_expert`` uses for ``env_id`` when none is given."""
    return DEFAULT_ALGO.get(env_id, "ppo")


def check_algo(algo: str) -> str:
    """``algo`` lower-cased if preflab can train it; ValueError saying what is, otherwise."""
    name = str(algo).lower()
    if name not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; use one of {', '.join(ALGOS)}")
    return name


def default_hyperparams(env_id: str, algo: str | None = None) -> dict[str, Any]:
    """The keyword arguments ``train_expert`` uses for ``algo`` on ``env_id`` (a fresh copy)."""
    algo = check_algo(algo or default_algo(env_id))
    return json.loads(json.dumps(HYPERPARAMS[algo].get(env_id, _ALGO_DEFAULTS[algo])))


def uses_vecnormalize(algo: str) -> bool:
    """PPO experts normalise observations with VecNormalize; SAC/TD3 ones see raw observations."""
    return algo == "ppo"


def algo_class(algo: str) -> type[BaseAlgorithm]:
    """SB3's class for ``algo`` (imports SB3)."""
    from stable_baselines3 import PPO, SAC, TD3

    classes: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3}
    return classes[check_algo(algo)]


# --------------------------------------------------------------------------- the algorithm's settings

# JSON's types, strictly: an integer setting takes 1000, not 1e3 or "1000"; a number
# setting takes 1 or 1.0 and keeps what it was given (so expert.json records it as given).
Number = StrictInt | StrictFloat
# SB3 also takes a callable schedule or a class for some of these; JSON can give neither.
TrainFreq = StrictInt | tuple[StrictInt, Literal["step", "episode"]]  # [1, "episode"] in JSON


class _AlgoSettings(BaseModel):
    """Settings every algorithm takes. Defaults are SB3's (tests/trainer/experts checks
    them against SB3's signatures); a run passes SB3 only the ones it was given."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    learning_rate: Number = 3e-4
    gamma: Number = 0.99
    policy_kwargs: dict[str, Any] | None = None  # net_arch, activation_fn ("tanh", "relu", "elu", "leaky_relu"), ...
    stats_window_size: StrictInt = 100
    tensorboard_log: StrictStr | None = None


class PPOSettings(_AlgoSettings):
    """PPO's settings (``stable_baselines3.PPO``)."""

    n_steps: StrictInt = 2048
    batch_size: StrictInt = 64
    n_epochs: StrictInt = 10
    gae_lambda: Number = 0.95
    clip_range: Number = 0.2
    clip_range_vf: Number | None = None
    normalize_advantage: StrictBool = True
    ent_coef: Number = 0.0
    vf_coef: Number = 0.5
    max_grad_norm: Number = 0.5
    use_sde: StrictBool = False
    sde_sample_freq: StrictInt = -1
    rollout_buffer_class: None = None
    rollout_buffer_kwargs: dict[str, Any] | None = None
    target_kl: Number | None = None


class _OffPolicySettings(_AlgoSettings):
    buffer_size: StrictInt = 1_000_000
    learning_starts: StrictInt = 100
    batch_size: StrictInt = 256
    tau: Number = 0.005
    train_freq: TrainFreq = 1
    gradient_steps: StrictInt = 1
    replay_buffer_class: None = None
    replay_buffer_kwargs: dict[str, Any] | None = None
    optimize_memory_usage: StrictBool = False
    n_steps: StrictInt = 1


class SACSettings(_OffPolicySettings):
    """SAC's settings (``stable_baselines3.SAC``)."""

    ent_coef: StrictStr | Number = "auto"  # "auto", "auto_0.1" or a number
    target_update_interval: StrictInt = 1
    target_entropy: StrictStr | Number = "auto"
    use_sde: StrictBool = False
    sde_sample_freq: StrictInt = -1
    use_sde_at_warmup: StrictBool = False


class TD3Settings(_OffPolicySettings):
    """TD3's settings (``stable_baselines3.TD3``) and the std of its Gaussian action noise."""

    learning_rate: Number = 1e-3
    policy_delay: StrictInt = 2
    target_policy_noise: Number = 0.2
    target_noise_clip: Number = 0.5
    action_noise_std: Number = 0.1  # preflab's: the NormalActionNoise sigma; 0 (or less): no noise


SETTINGS: dict[str, type[_AlgoSettings]] = {"ppo": PPOSettings, "sac": SACSettings, "td3": TD3Settings}


def _settings_problem(algo: str, exc: ValidationError) -> str:
    """The ValidationError of ``algo``'s settings in one line: unknown keys with the
    algorithm's list, then each bad value and what it should be."""
    name = algo.upper()
    unknown: list[str] = []
    bad: dict[str, tuple[list[str], Any]] = {}
    for err in exc.errors(include_url=False):
        key = str(err["loc"][0]) if err["loc"] else "settings"
        if err["type"] == "extra_forbidden":
            unknown.append(key)
            continue
        msgs, _ = bad.setdefault(key, ([], err["input"]))  # a union's members each say why
        if err["msg"] not in msgs:
            msgs.append(err["msg"])
    parts = []
    if unknown:
        known = ", ".join(sorted(SETTINGS[algo].model_fields))
        parts.append(f"{name} has no setting {', '.join(map(repr, sorted(unknown)))}; its settings: {known}")
    for key, (msgs, value) in bad.items():
        why = " or ".join([msgs[0], *(m[:1].lower() + m[1:] for m in msgs[1:])])
        parts.append(f"{name} setting {key!r}: {why} (got {value!r})")
    return "; ".join(parts)


def check_settings(algo: str, params: dict[str, Any]) -> None:
    """ExpertSettingsError (a ValueError) naming any key of ``params`` that ``algo`` does
    not take and any value of the wrong type."""
    algo = check_algo(algo)
    try:
        SETTINGS[algo].model_validate(params)
    except ValidationError as exc:
        raise ExpertSettingsError(_settings_problem(algo, exc)) from None


def resolve_hyperparams(env_id: str, algo: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """``algo``'s settings on ``env_id``: the env's defaults, then ``overrides`` key by key,
    validated; as JSON values, the dict a run records and passes to SB3."""
    algo = check_algo(algo)
    given = default_hyperparams(env_id, algo)
    given.update(json.loads(json.dumps(overrides or {})))
    try:
        settings = SETTINGS[algo].model_validate(given)
    except ValidationError as exc:
        raise ExpertSettingsError(_settings_problem(algo, exc)) from None
    return settings.model_dump(mode="json", exclude_unset=True)


# --------------------------------------------------------------------------- the run's settings


class ExpertConfig(BaseModel):
    """Everything ``train_expert`` needs to know about a run: what to train, where, for how
    long, how often to checkpoint and evaluate, and what becomes the expert.

    ``hyperparams`` override the env's defaults for the algorithm key by key
    (``default_hyperparams``) and are checked against it (``PPOSettings`` …) on
    construction. A resumed run (``resume=True``) continues from the newest checkpoint in
    ``checkpoint_dir`` with the algorithm, seed, env count and settings it started with,
    up to ``total_timesteps`` in all; it takes no ``hyperparams``.
    Bad values raise :class:`ExpertSettingsError` naming each one.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    env_id: StrictStr
    out_dir: Path  # model.zip, expert.json, train_log.csv (+ vecnormalize.pkl for PPO)
    total_timesteps: StrictInt = Field(gt=0)  # env steps in all, across resumes
    seed: StrictInt = 0
    algo: str | None = None  # ppo, sac, td3; None: the env's default (default_algo), on resume the run's
    checkpoint_dir: Path | None = None  # None: out_dir/checkpoints (keep them out of anything you ship)
    checkpoint_every: StrictInt = Field(50_000, gt=0)
    keep_checkpoints: StrictInt = 3  # the newest ones kept (at least 1)
    resume: StrictBool = False
    n_envs: StrictInt = Field(1, ge=1)
    hyperparams: dict[str, Any] = Field(default_factory=dict)
    eval_episodes: StrictInt = Field(10, ge=1)  # the final evaluation, for expert.json
    eval_every: StrictInt = Field(25_000, ge=0)  # steps between periodic evaluations; 0: none
    eval_every_episodes: StrictInt = Field(5, ge=1)
    final_model: Literal["best", "last"] | None = None  # None: best for SAC/TD3, last for PPO
    replay_buffer_checkpoints: StrictBool = True  # SAC/TD3: the newest checkpoint holds the replay buffer
    log_every: StrictInt = Field(10_000, ge=1)  # steps between progress lines

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise ExpertSettingsError(_config_problem(exc)) from None

    @field_validator("algo")
    @classmethod
    def _known_algo(cls, algo: str | None) -> str | None:
        return None if algo is None else check_algo(algo)

    @model_validator(mode="after")
    def _settings_fit_the_algorithm(self) -> ExpertConfig:
        if self.hyperparams:
            if self.resume:
                raise ValueError(
                    "a resumed run keeps the settings it started with; drop hyperparams "
                    "(see the checkpoint's train_state.json)"
                )
            resolve_hyperparams(self.env_id, self.algo or default_algo(self.env_id), self.hyperparams)
        return self

    @property
    def ckpt_dir(self) -> Path:
        """Where the checkpoints go (``checkpoint_dir``, else ``out_dir/checkpoints``)."""
        return self.checkpoint_dir if self.checkpoint_dir is not None else self.out_dir / "checkpoints"

    def new_run_settings(self) -> tuple[str, dict[str, Any]]:
        """(algorithm, its resolved settings) for a run that starts from nothing."""
        algo = self.algo or default_algo(self.env_id)
        return algo, resolve_hyperparams(self.env_id, algo, self.hyperparams)


def _config_problem(exc: ValidationError) -> str:
    """An ExpertConfig's ValidationError in one line: each bad setting, why, and the value."""
    parts = []
    for err in exc.errors(include_url=False):
        if err["type"] in ("value_error", "assertion_error"):
            message = str(err.get("ctx", {}).get("error", err["msg"]))  # ours, already naming the setting
            parts.append(message if not err["loc"] else f"{err['loc'][0]}: {message}")
            continue
        name = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            parts.append(f"{name}: no such setting; the settings: {', '.join(ExpertConfig.model_fields)}")
        else:
            parts.append(f"{name}: {err['msg']} (got {err['input']!r})")
    return "; ".join(parts)
