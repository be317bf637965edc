"""Product settings chosen by the benchmark grid (kept in a light module: the worker and
the CLI import it without pulling in torch).

``PRODUCT_PPO_LR``: the learning rate ``preflab run`` and the worker fine-tune with.
SB3's 3e-4 (``PPOConfig``'s and ``RunConfig``'s default, the grid's baseline) made single
PPO updates reach an approximate KL of 0.5-13 and lost the expert-level policy within a
few rounds; 1e-4 kept it (docs/results.md: ``bc_pref`` against ``bc_pref+lowlr``;
docs/trainer.md, "Why PPO loses the policy it found").
"""

from trainer.labels import labels_schedule

PRODUCT_PPO_LR = 1e-4

# Settings ``preflab run`` and the worker use on one env unless told otherwise, each
# chosen by that env's grid (docs/trainer.md, "Humanoid: PPO from BC keeps the clone only
# with the BC term"). On Humanoid-v5 PPO lost the cloned policy's return within two rounds
# however it was run, on the true reward too, until the BC term stayed on: a KL limit of
# 0.03 per update (17 action dimensions at std 0.15) and the BC term at full weight.
#
# On Hopper-v5 PPO sees a low reward (−3, in the learned reward's normalised units) on the
# steps after the env would have ended the episode: with no clip after a fall the reward
# model never sees a lying body, and what it pays there is a guess PPO can exploit. The
# grid's `bc_pref+lowlr+alive+fall` against `bc_pref+lowlr+alive` (docs/results.md).
# And PPO's learning rate falls linearly from 1e-4 to 0 over the run (1.0: on): with a
# constant rate, half the runs lost 0.1-0.9 of the expert's return in one round late
# on, their final round included; annealed, the same seeds climbed round after round
# (`bc_pref+lowlr+alive+fall+anneal` against `bc_pref+lowlr+alive+fall`, 500 labels).
# At 100 labels one annealed run never left BC's level, where the constant rate's
# climbed to 0.97 from round 5 (docs/trainer.md, "Late collapses").
# And round 1 asks for at least 25 labels, on the cloned policy's segments, before PPO
# first moves it (``first_round_min_labels``): at 100 labels (10 a round) the annealed
# rate left one of 2 seeds at BC's level for good; with 25 in round 1 both seeds climbed
# (`bc_pref+lowlr+alive+fall+anneal+front` against `…+anneal`). A quarter of the labels
# in round 1 at 500 did no better (docs/trainer.md, "Labels up front"), so from 250
# labels (25 a round) up nothing changes, and round 1 never takes more than a quarter.
ENV_PRODUCT_SETTINGS: dict[str, dict[str, float]] = {
    "Humanoid-v5": {"ppo_target_kl": 0.03, "bc_floor": 1.0},
    "Hopper-v5": {"fallen_learned_reward": -3.0, "ppo_lr_anneal": 1.0, "first_round_min_labels": 25},
}

# The word that, given for ``fallen_learned_reward`` (worker) or ``--fallen-reward``
# (``preflab run``), turns the env's product value off: the reward model's own value.
LEARNED = "learned"


def fallen_reward_setting(env_id: str, given: float | str | None) -> float | None:
    """PPO's reward after a fall: ``given`` (a number, or ``LEARNED`` for none), else the
    env's product value (None: the learned reward as it is)."""
    if given == LEARNED:
        return None
    return product_setting(env_id, "fallen_learned_reward", given if given is None else float(given), None)


def lr_anneal_setting(env_id: str, given: bool | None) -> bool:
    """Whether PPO's learning rate falls linearly to 0 over the run: ``given``, else the
    env's product value (off where the env has none)."""
    if given is not None:
        return bool(given)
    return bool(ENV_PRODUCT_SETTINGS.get(env_id, {}).get("ppo_lr_anneal", 0.0))


# The most of a run's labels that the first-round minimum takes for round 1: the share
# the grid measured (`…+front`, 25 of 100 labels).
FIRST_ROUND_MOST_SHARE = 0.25


def first_round_share_setting(env_id: str, given: float | None, labels: int, rounds: int) -> float:
    """The share of a run's ``labels`` that ``preflab run`` asks for in round 1: ``given``,
    else what lifts round 1 to the env's ``first_round_min_labels``
    (:func:`first_round_share_for`)."""
    if given is not None:
        return float(given)
    least = int(product_setting(env_id, "first_round_min_labels", None) or 0)
    return first_round_share_for(least, labels, rounds)


def first_round_share_for(least: int, labels: int, rounds: int) -> float:
    """The share of ``labels`` that gives round 1 at least ``least`` labels: 0 (an even
    split) where the split already gives round 1 that many. Never more than a quarter of
    the labels (the most the grid measured), nor so many that a later round goes without."""
    if rounds <= 1:
        return 0.0
    first = min(least, round(labels * FIRST_ROUND_MOST_SHARE), labels - (rounds - 1))
    if first <= labels_schedule(labels, rounds)[0]:
        return 0.0
    return first / labels


def first_round_labels_setting(env_id: str, given: int | None, labels_per_round: int, most: int | None = None) -> int:
    """The labels the worker's first refit waits for: ``given`` (0: ``labels_per_round``),
    else ``labels_per_round`` lifted to the env's ``first_round_min_labels``, but not past
    ``most`` (the labels the first round's clips can give: their pairs × labels per pair)."""
    if given is not None:
        return int(given) if given > 0 else labels_per_round
    least = int(product_setting(env_id, "first_round_min_labels", None) or 0)
    if most is not None:
        least = min(least, most)
    return max(labels_per_round, least)


def product_setting(env_id: str, name: str, given: float | None, fallback: float | None = 0.0) -> float | None:
    """``given`` when the user set it; else ``name``'s product value on ``env_id``, or
    ``fallback`` where the env has none."""
    if given is not None:
        return float(given)
    return ENV_PRODUCT_SETTINGS.get(env_id, {}).get(name, fallback)
