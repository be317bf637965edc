"""The one model of every learning setting, and the presets that give the product defaults.

``LearningSettings`` is what a run of the learning loop is: the server validates an
experiment's ``config`` with it (without importing the trainer), the worker and
``preflab run`` run from it, and every run saves it resolved (``config.json``).

Each field has one name, one type, one default and one line of meaning. The defaults are
the benchmark grid's baseline (SB3's PPO settings); the product's defaults are presets,
data in ``presets.toml``, applied by :func:`resolve`. ``docs/configuration.md`` is
generated from this module (``preflab config docs``).

Kept free of torch, numpy and gymnasium: the web server imports it.
"""

from __future__ import annotations

import json
import math
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

from app.contract.choices import SLIGHT_TARGET

PRESETS_FILE = Path(__file__).with_name("presets.toml")
PRODUCT = "product"
"""The preset every env starts from in the product (``[product]`` in presets.toml)."""
BASELINE = "baseline"
"""No preset: the model's own defaults (the benchmark grid's baseline)."""
LEARNED = "learned"
"""Given for ``fallen_learned_reward``: no fixed reward after a fall (stored as null)."""

METHODS = ("bc_pref", "pref_only", "bc_only", "true_reward")
Method = Literal["bc_pref", "pref_only", "bc_only", "true_reward"]
Flag = Annotated[bool, Strict()]
"""A switch: true or false only (not "yes", 1 or "on")."""

# Settings that only an in-process run (``preflab run``, the grid) uses; an experiment
# gets its labels from people or a teacher over REST and its env from its own column.
RUN_ONLY = frozenset({"env_id", "teacher", "teacher_params"})


def _group(name: str) -> dict[str, Any]:
    return {"group": name}


def setting(default: Any, meaning: str, group: str, **limits: Any) -> Any:
    """A field with its one-line meaning and the group the docs list it under."""
    return Field(default, description=meaning, json_schema_extra=_group(group), **limits)


class LearningSettings(BaseModel):
    """Every setting of one run of the learning loop (BC → clips → labels → reward fit →
    PPO → evaluation → pick)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # ---------------------------------------------------------------- what runs
    env_id: str = setting("Hopper-v5", "Gymnasium MuJoCo env id (an experiment's own env_id column).", "run")
    method: Method = setting(
        "bc_pref",
        "bc_pref: BC then preferences; pref_only: preferences from a random policy; bc_only: "
        "the clone alone; true_reward: BC then PPO on the env's reward.",
        "run",
    )
    seed: int = setting(0, "Seed of every random draw of the run.", "run", ge=0)
    demos: str | None = setting(None, "Demo file (.npz); null: the bundled demos of the env.", "run")
    teacher: str = setting(
        "oracle", "In-process runs: the synthetic teacher (oracle, stoc, mistake, skip, myopic, equal).", "run"
    )
    teacher_params: dict[str, float] = setting({}, "In-process runs: the teacher's knobs (e.g. eps_mistake).", "run")

    # ---------------------------------------------------------------- budgets
    labels: int = setting(500, "Label budget: usable labels (left, right, equal) over the whole run.", "budget", ge=1)
    steps: int = setting(1_000_000, "PPO step budget over the whole run.", "budget", ge=1)
    rounds: int = setting(10, "Rounds of label → reward fit → PPO; each gets steps / rounds PPO steps.", "budget", ge=1)
    first_round_labels: float = setting(
        0.0,
        "Share of the labels asked for in round 1, on the first policy's clips (0: from first_round_min_labels).",
        "budget",
        ge=0.0,
        lt=1.0,
    )
    first_round_min_labels: int = setting(
        0,
        "Round 1 asks for at least this many labels (at most a quarter of the budget); 0: an even split.",
        "budget",
        ge=0,
    )

    # ---------------------------------------------------------------- demos and BC
    demo_episodes: int = setting(0, "Whole demo episodes kept, drawn by seed (0: all).", "bc", ge=0)
    n_demo_segments: int = setting(
        5, "Demo windows BC trains on (0: every transition of the kept episodes).", "bc", ge=0
    )
    demo_segment_len: int = setting(60, "Steps per demo window.", "bc", ge=2)
    bc_updates: int = setting(1000, "BC gradient steps.", "bc", ge=1)
    bc_batch_size: int = setting(10_000, "BC minibatch size (transitions).", "bc", ge=1)
    bc_val_episodes: float = setting(
        0.0,
        "Share of demo episodes BC holds out to validate on (0: none); with some, BC stops after bc_patience "
        "updates without a new lowest validation loss and keeps the weights of the lowest.",
        "bc",
        ge=0.0,
        lt=1.0,
    )
    bc_patience: int = setting(200, "BC updates without a new lowest validation loss before it stops.", "bc", ge=1)
    bc_std_scaled: Flag = setting(
        False, "After BC the policy samples with std 0.37 × each action's half range (false: 0.37).", "bc"
    )

    # ---------------------------------------------------------------- clips and queries
    segment_seconds: float = setting(
        1.5, "Length of a segment to label (a clip), in seconds.", "clips", gt=0.0, le=60.0
    )
    segments_per_round: int = setting(
        0,
        "Segments rolled out per round (0: enough for candidates_factor × the round's pairs, at least 20).",
        "clips",
        ge=0,
    )
    query_strategy: Literal["disagreement", "uniform"] = setting(
        "disagreement", "Pairs to label: where the reward ensemble disagrees most, or uniform.", "clips"
    )
    candidates_factor: int = setting(10, "Candidate pairs scored per pair asked.", "clips", ge=1)
    skip_fallen_windows: Flag = setting(False, "No clip starts after the policy has fallen.", "clips")
    training_horizon: int = setting(0, "Steps per training episode (0: 400).", "clips", ge=0)

    # ---------------------------------------------------------------- reward model
    val_fraction: float = setting(
        0.2, "Share of labels held out to validate the reward model.", "reward", ge=0.0, lt=1.0
    )
    ensemble_size: int = setting(3, "Reward ensemble members.", "reward", ge=1)
    reliability_weights: Flag = setting(
        True,
        "Weight each label in the reward fit by its labeller's reliability (gold answers and agreement; "
        "a new labeller 1, one at chance 0).",
        "reward",
    )
    drop_flagged_labellers: Flag = setting(
        True, "Leave flagged labellers' labels out of the reward fit (they stay stored and exported).", "reward"
    )
    reward_epochs: int = setting(40, "Reward fit epochs per round.", "reward", ge=1)
    slight_preference_target: float = setting(
        SLIGHT_TARGET,
        "What a 'slightly better' answer teaches: P(chosen clip better), a soft target (much better: 1).",
        "reward",
        gt=0.5,
        lt=1.0,
    )

    # ---------------------------------------------------------------- PPO
    n_envs: int = setting(8, "Envs stepped together in PPO.", "ppo", ge=1)
    ppo_n_steps: int = setting(0, "Steps per env per PPO update (0: 2048 / n_envs).", "ppo", ge=0)
    ppo_lr: float = setting(3e-4, "PPO learning rate.", "ppo", gt=0.0)
    ppo_lr_anneal: Flag = setting(False, "PPO's learning rate falls linearly to 0 over the run's steps.", "ppo")
    ppo_target_kl: float = setting(
        0.0, "Stop a PPO update's epochs once its approximate KL passes 1.5 × this (0: no limit).", "ppo", ge=0.0
    )
    ppo_n_epochs: int = setting(10, "Passes over each PPO rollout.", "ppo", ge=1)
    ppo_gamma: float = setting(
        0.99, "PPO's discount: how much a reward k steps ahead counts (γ^k).", "ppo", gt=0.0, le=1.0
    )
    ppo_gae_lambda: float = setting(
        0.95, "PPO's GAE λ: bias (0) against variance (1) of advantages.", "ppo", ge=0.0, le=1.0
    )
    ppo_batch_size: int = setting(64, "PPO minibatch size.", "ppo", ge=2)
    value_warmup_timesteps: int = setting(20_000, "Critic-only PPO steps before the first policy update.", "ppo", ge=0)
    value_rewarmup_timesteps: int = setting(
        2048, "Critic-only PPO steps at the start of each later round (the reward was refitted).", "ppo", ge=0
    )
    bc_coef: float = setting(1.0, "Weight of the BC term during PPO (0: off).", "ppo", ge=0.0)
    bc_decay_fraction: float = setting(
        0.25, "Share of the run's steps over which the BC term decays to bc_floor.", "ppo", ge=0.0, le=1.0
    )
    bc_floor: float = setting(0.0, "The BC term never decays below this share of bc_coef.", "ppo", ge=0.0, le=1.0)
    fallen_learned_reward: float | None = setting(
        None,
        "PPO's reward on steps after the env would have ended the episode, in the learned reward's "
        "normalised units (null or 'learned': the learned reward as it is).",
        "ppo",
    )
    true_reward_bc_term: Flag = setting(False, "true_reward only: keep the BC term during PPO.", "ppo")

    # ---------------------------------------------------------------- evaluation
    eval_episodes: int = setting(
        10, "True-env episodes per evaluation (deterministic, fixed seeds).", "evaluation", ge=1
    )

    # ---------------------------------------------------------------- labelling (experiments only)
    labels_per_pair: int = setting(1, "Labellers asked per pair (overlap).", "labelling", ge=1)
    gold_rate: float = setting(
        0.1,
        "Chance that a labeller's next new pair is a gold pair (known answer) they have not answered, "
        "while they have other pairs to label (0: no gold).",
        "labelling",
        ge=0.0,
        le=1.0,
    )
    auto_gold_share: float = setting(
        0.0,
        "The worker adds this share of a round's new pairs again as gold pairs of its own: a clip where the "
        "agent stays up against one where it falls in the first half, the upright clip the answer (0: none).",
        "labelling",
        ge=0.0,
        le=1.0,
    )
    preference_strength: Flag = setting(
        False,
        "Ask how much better: much or slightly (slightly gives the soft target slight_preference_target).",
        "labelling",
    )
    max_backlog: int = setting(60, "Open pairs never exceed this many.", "labelling", ge=1)
    label_timeout_s: float = setting(
        900.0, "After waiting this long, a round goes on with at least min_labels labels.", "labelling", gt=0.0
    )
    min_labels: int = setting(5, "Labels a round needs before the timeout may end its wait.", "labelling", ge=1)
    clip_width: int = setting(320, "Clip width in pixels.", "labelling", ge=16, le=4096)
    clip_height: int = setting(240, "Clip height in pixels.", "labelling", ge=16, le=4096)
    clip_fps: float = setting(30.0, "Clip frames per second.", "labelling", gt=0.0, le=240.0)
    preview_fits: Flag = setting(
        True,
        "While a round waits for labels, refit a copy of the reward model on those in so far, with a quarter of its epochs (the dashboard's "
        "live fit; the round's own fit is unchanged).",
        "labelling",
    )
    poll_seconds: float = setting(
        2.0, "How often a waiting worker looks for new labels.", "labelling", gt=0.0, le=3600.0
    )

    @field_validator("fallen_learned_reward", mode="before")
    @classmethod
    def _learned_means_none(cls, value: Any) -> Any:
        if value == LEARNED:
            return None
        if isinstance(value, str):
            raise ValueError(f"must be a number or {LEARNED!r}")
        return value

    @field_validator("teacher_params")
    @classmethod
    def _finite_params(cls, value: dict[str, float]) -> dict[str, float]:
        bad = [k for k, v in value.items() if not math.isfinite(v)]
        if bad:
            raise ValueError(f"not finite: {', '.join(bad)}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> LearningSettings:
        from app.contract.budget import first_round_share_fits, labels_schedule

        if self.uses_labels and self.labels < self.rounds:
            raise ValueError(f"labels {self.labels} is fewer than one per round (rounds {self.rounds})")
        if self.uses_labels and not first_round_share_fits(self.labels, self.rounds, self.first_round_labels):
            later = self.labels - labels_schedule(self.labels, self.rounds, self.first_round_labels)[0]
            raise ValueError(
                f"first_round_labels {self.first_round_labels} leaves {later} labels for the "
                f"{self.rounds - 1} later rounds; lower it or raise labels"
            )
        return self

    # ---------------------------------------------------------------- derived
    @property
    def uses_labels(self) -> bool:
        return self.method in ("bc_pref", "pref_only")

    def round_labels(self) -> list[int]:
        """Labels asked for in rounds 1..rounds (the one rule both paths follow)."""
        from app.contract.budget import first_round_share_for, labels_schedule

        share = self.first_round_labels or first_round_share_for(self.first_round_min_labels, self.labels, self.rounds)
        return labels_schedule(self.labels, self.rounds, share)

    def round_steps(self) -> int:
        """PPO steps per round."""
        return max(1, self.steps // self.rounds)

    def dump(self) -> dict[str, Any]:
        """Every setting, as JSON-ready data (``config.json``)."""
        return self.model_dump(mode="json")

    def changed(self, **updates: Any) -> LearningSettings:
        """A validated copy with ``updates`` applied."""
        return LearningSettings.model_validate({**self.model_dump(), **updates})


_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")


def text_value(name: str, raw: str) -> Any:
    """A setting's value as typed on a command line (``--set name=raw``): a switch from
    true/false/yes/no/on/off/1/0, anything else read as JSON where it parses (3, 1e-4,
    null), else the text itself; the model then checks it."""
    field = LearningSettings.model_fields.get(name)
    if field is not None and field.annotation in (bool, Flag):
        low = raw.strip().lower()
        if low in _TRUE or low in _FALSE:
            return low in _TRUE
        raise ValueError(f"{raw!r} is not true or false")
    try:
        return json.loads(raw)
    except ValueError:
        return raw


class SettingsError(ValueError):
    """Settings that do not validate; the message names each bad one and why."""


@lru_cache(maxsize=1)
def presets() -> dict[str, dict[str, Any]]:
    """``{"product": {...}, "<env id>": {...}}`` from presets.toml."""
    data = tomllib.loads(PRESETS_FILE.read_text())
    out: dict[str, dict[str, Any]] = {PRODUCT: dict(data.get(PRODUCT, {}))}
    out.update({env: dict(values) for env, values in data.get("env", {}).items()})
    return out


def preset_values(env_id: str, preset: str = PRODUCT) -> dict[str, Any]:
    """What the preset sets on ``env_id`` (the product layer, then the env's own)."""
    if preset == BASELINE:
        return {}
    if preset != PRODUCT:
        raise SettingsError(f"unknown preset {preset!r}; use {PRODUCT!r} or {BASELINE!r}")
    return {**presets()[PRODUCT], **presets().get(env_id, {})}


def resolve(env_id: str, given: dict[str, Any] | None = None, *, preset: str = PRODUCT) -> LearningSettings:
    """The settings a run of ``env_id`` uses: the model's defaults, then the preset, then
    ``given`` (an experiment's config, ``--set`` values). Raises SettingsError naming
    every unknown or bad setting."""
    # A setting that lost its comparison and left preflab (RETIRED), given at the value that
    # meant "off" (as configs saved before its removal hold it), says nothing: it is dropped.
    given = {k: v for k, v in (given or {}).items() if not (k in RETIRED and v == RETIRED[k])}
    if "env_id" in given and given["env_id"] != env_id:
        raise SettingsError(f"env_id is {env_id!r} here; it cannot be set to {given['env_id']!r}")
    values = {**preset_values(env_id, preset), **given, "env_id": env_id}
    try:
        return LearningSettings.model_validate(values)
    except ValidationError as exc:
        raise SettingsError(describe(exc)) from None


def describe(exc: ValidationError) -> str:
    """A ValidationError in one line: each bad setting and why, plus the valid names."""
    parts = []
    unknown = []
    for err in exc.errors():
        name = ".".join(str(p) for p in err["loc"]) or "settings"
        if err["type"] == "extra_forbidden":
            unknown.append(name)
            continue
        parts.append(f"{name}: {err['msg']}" + (f" (got {err['input']!r})" if name != "settings" else ""))
    if unknown:
        hint = RETIRED_HINTS.get(unknown[0], "")
        parts.insert(
            0,
            f"unknown setting(s) {', '.join(sorted(unknown))}{hint}; valid ones: {', '.join(LearningSettings.model_fields)}",
        )
    return "bad setting(s): " + "; ".join(parts)


RETIRED: dict[str, Any] = {"rollback": False, "demo_prefs": 0, "norm_random_steps": 0, "reward_disagreement": 0.0}
"""Settings removed with the grid variants that used them, which lost their comparison
(archived in trainer/bench/grid_methods.toml), and each one's "off" value: a config
holding that value resolves as if it did not name the setting; any other value is refused."""

# Worker settings of earlier versions, and what replaced them.
RETIRED_HINTS = {
    **dict.fromkeys(RETIRED, " (retired: it lost its comparison; its results stay in the archived grids)"),
    "labels_per_round": " (replaced by labels, the run's budget, split over rounds)",
    "ppo_steps_per_round": " (replaced by steps, the run's budget, split over rounds)",
    "max_rounds": " (replaced by rounds)",
    "val_every": " (replaced by val_fraction)",
    "bc_decay_timesteps": " (replaced by bc_decay_fraction)",
    "pairs_per_round": " (a round publishes the pairs its labels need)",
    "min_backlog": " (a round keeps open the pairs its labels still need)",
    "width": " (replaced by clip_width)",
    "height": " (replaced by clip_height)",
    "fps": " (replaced by clip_fps)",
}


def experiment_problem(env_id: str, config: dict[str, Any]) -> str | None:
    """What an experiment's ``config`` gets wrong, in words (None: nothing). An experiment
    may not set the in-process-only settings (``RUN_ONLY``)."""
    if not isinstance(config, dict):
        return "config must be an object of settings"
    own = sorted(RUN_ONLY & set(config))
    if own:
        return f"{', '.join(own)} cannot be set on an experiment (the env is the experiment's own; labels come from labellers)"
    try:
        resolve(env_id, config)
    except SettingsError as exc:
        return str(exc)
    return None


GROUPS = {
    "run": "What runs",
    "budget": "Budgets",
    "bc": "Demos and behavioural cloning",
    "clips": "Clips and queries",
    "reward": "Reward model",
    "ppo": "PPO fine-tuning",
    "evaluation": "Evaluation",
    "labelling": "Labelling (experiments; a run resumes with these changed)",
}


def reference_markdown() -> str:
    """``docs/configuration.md``: every setting with its type, default, presets and meaning."""
    envs = sorted(k for k in presets() if k != PRODUCT)
    lines = [
        "# Configuration",
        "",
        "<!-- Generated from app/contract/settings.py and presets.toml by `preflab config docs`; do not edit. -->",
        "",
        "Every learning setting of preflab, in one model (`app.contract.settings.LearningSettings`).",
        "An experiment's `config` (`preflab experiment create --set KEY=VALUE`, the REST API) and",
        "`preflab run --set KEY=VALUE` set any of them; the rest come from the presets",
        "(`app/contract/presets.toml`): the model's default, then `product`, then the env's own.",
        "`preflab config show --env ENV` (or `--experiment NAME`) prints what a run resolves to, and",
        "every run saves it as `config.json`.",
        "",
    ]
    fields = LearningSettings.model_fields
    for group, title in GROUPS.items():
        lines += [f"## {title}", "", "| setting | type | default | product | " + " | ".join(envs) + " | meaning |"]
        lines.append("|---" * (5 + len(envs)) + "|")
        for name, f in fields.items():
            if not isinstance(f.json_schema_extra, dict) or f.json_schema_extra.get("group") != group:
                continue
            kind = str(f.annotation).replace("typing.", "").replace("<class '", "").replace("'>", "")
            cells = [f"`{name}`", kind.replace("|", "or"), _show(f.default)]
            cells.append(_show(presets()[PRODUCT][name]) if name in presets()[PRODUCT] else "")
            cells += [_show(presets()[env][name]) if name in presets()[env] else "" for env in envs]
            cells.append(str(f.description).replace("|", "\\|"))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _show(value: Any) -> str:
    return f"`{json.dumps(value)}`"
