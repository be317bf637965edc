"""Label choices: the one place that names them and says what each means for training.

The server stores and checks them (``app.models``, the API's schema, the labelling page's
key map); the trainer turns them into targets (``preference_target``). A label is stored
against clip ids (which clip was shown left, which right, and the choice), never as a
bare "left"/"right", so the meaning survives re-randomised layouts.

An experiment may also ask *how much* better (its ``preference_strength`` setting): a
left/right answer then carries a strength, ``much`` or ``slightly``. ``much`` (and no
strength at all) is the hard target 1/0; ``slightly`` is a soft one (the setting
``slight_preference_target``, 0.75 by default: "left is slightly better" teaches
P(left better) = 0.75). Only left and right have a strength.

Part of the shared contract: it imports nothing, so either side may use it.
"""

from __future__ import annotations

LEFT = "left"
RIGHT = "right"
EQUAL = "equal"
CANT_TELL = "cant_tell"
SKIP = "skip"

CHOICES: tuple[str, ...] = (LEFT, RIGHT, EQUAL, CANT_TELL, SKIP)
# Choices that carry a preference the reward model trains on.
USABLE_CHOICES: frozenset[str] = frozenset({LEFT, RIGHT, EQUAL})

MUCH = "much"
SLIGHTLY = "slightly"
STRENGTHS: tuple[str, ...] = (MUCH, SLIGHTLY)
# Choices that may carry a strength: the two that say one clip is better.
STRENGTH_CHOICES: tuple[str, ...] = (LEFT, RIGHT)
SLIGHT_TARGET = 0.75
"""P(chosen clip better) that a "slightly better" answer teaches, unless a run sets
``slight_preference_target``."""


def check_choice(choice: str) -> str:
    """Return ``choice`` or raise a ValueError naming the valid ones."""
    if choice not in CHOICES:
        raise ValueError(f"unknown label choice {choice!r}; expected one of {', '.join(CHOICES)}")
    return choice


def check_strength(choice: str, strength: str | None) -> str | None:
    """Return ``strength`` or raise a ValueError saying why it cannot go with ``choice``."""
    if strength is None:
        return None
    if strength not in STRENGTHS:
        raise ValueError(f"unknown strength {strength!r}; expected one of {', '.join(STRENGTHS)} (or none)")
    if choice not in STRENGTH_CHOICES:
        raise ValueError(f"{choice!r} answers have no strength; only {' and '.join(STRENGTH_CHOICES)} answers do")
    return strength


def preference_target(
    choice: str,
    left_clip_id: int,
    right_clip_id: int,
    strength: str | None = None,
    *,
    slight_target: float = SLIGHT_TARGET,
) -> tuple[int, int, float] | None:
    """What a label teaches: ``(clip_a, clip_b, P(a preferred))``, or None if nothing.

    ``clip_a`` is always the clip shown on the left, so the target reads as
    "probability that the left clip is better":

    - ``left``  → (left, right, 1.0); ``slightly`` left → (left, right, slight_target)
    - ``right`` → (left, right, 0.0); ``slightly`` right → (left, right, 1 - slight_target)
    - ``equal`` → (left, right, 0.5)
    - ``cant_tell`` / ``skip`` → None: kept and exported, never trained on.

    A strength of ``much``, or none, is the hard target.
    """
    target = {LEFT: 1.0, RIGHT: 0.0, EQUAL: 0.5}.get(check_choice(choice))
    if check_strength(choice, strength) == SLIGHTLY:
        target = slight_target if choice == LEFT else 1.0 - slight_target
    if target is None:
        return None
    return left_clip_id, right_clip_id, target
