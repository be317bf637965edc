"""Label choices: the one place that names them and says what each means for training.

The server stores and checks them (``app.models``, the API's schema, the labelling page's
key map); the trainer turns them into targets (``preference_target``). A label is stored
against clip ids (which clip was shown left, which right, and the choice), never as a
bare "left"/"right", so the meaning survives re-randomised layouts.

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


def check_choice(choice: str) -> str:
    """Return ``choice`` or raise a ValueError naming the valid ones."""
    if choice not in CHOICES:
        raise ValueError(f"unknown label choice {choice!r}; expected one of {', '.join(CHOICES)}")
    return choice


def preference_target(choice: str, left_clip_id: int, right_clip_id: int) -> tuple[int, int, float] | None:
    """What a label teaches: ``(clip_a, clip_b, P(a preferred))``, or None if nothing.

    ``clip_a`` is always the clip shown on the left, so the target reads as
    "probability that the left clip is better":

    - ``left``  → (left, right, 1.0)
    - ``right`` → (left, right, 0.0)
    - ``equal`` → (left, right, 0.5)
    - ``cant_tell`` / ``skip`` → None: kept and exported, never trained on.
    """
    target = {LEFT: 1.0, RIGHT: 0.0, EQUAL: 0.5}.get(check_choice(choice))
    if target is None:
        return None
    return left_clip_id, right_clip_id, target
