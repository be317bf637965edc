"""Where a round's labels come from: the ``LabelSource`` a run is given, its answers
(``Answer``), and the in-process source, ``TeacherLabels`` (a synthetic teacher). The
worker's source, the database, is ``trainer.worker.labels``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.contract.choices import USABLE_CHOICES
from app.contract.settings import LearningSettings
from trainer.types import Segment


def choose_pairs(
    reward_model: Any,
    segments: Sequence[Segment],
    n_pairs: int,
    *,
    rng: np.random.Generator,
    strategy: str = "disagreement",
    candidates_factor: int = 10,
    exclude: set[tuple[int, int]] | None = None,
) -> list[tuple[int, int]]:
    """Pairs (indices into ``segments``) to label: most-disagreed, or uniform without a model."""
    from trainer.reward_model import select_pairs

    return select_pairs(
        reward_model, segments, n_pairs, rng=rng, candidates_factor=candidates_factor, strategy=strategy,
        exclude=exclude or None,
    )  # fmt: skip


def label_pairs(
    teacher: Any, segments: Sequence[Segment], pairs: Sequence[tuple[int, int]], rng: np.random.Generator
) -> list[str]:
    """The teacher's choice for each pair, the first segment shown on the left."""
    return [teacher.label(segments[i].true_rewards, segments[j].true_rewards, rng) for i, j in pairs]


@dataclass
class Answer:
    """One label as the loop sees it: the two segments by name (relative to the run's
    ``segments/``), the left one first, the choice, and who gave it (a labeller's id; None
    for a synthetic teacher). ``strength``: how much better (``much``, ``slightly``) where
    the experiment asks; None where not said (in-process teachers never say). A segment
    not given is loaded."""

    left: str
    right: str
    choice: str
    left_segment: Segment | None = None
    right_segment: Segment | None = None
    labeller_id: int | None = None
    strength: str | None = None


Preview = Callable[[Sequence["Answer"]], Any]
"""Fits a copy of the reward model on the run's labels plus a round's answers so far;
returns the fit's report (``FitReport``) or None where no answer is usable yet."""


class LabelSource:
    """Where a round's labels come from. ``collect`` gets the round's segments (rolled
    from the policy the previous round left) and the number of usable labels the round
    asks for, and returns the answers; ``state``/``restore`` carry what the source must
    remember across rounds into the run's state file."""

    def collect(
        self,
        r: int,
        segments: list[Segment],
        n: int,
        reward_model: Any,
        rng: np.random.Generator,
        preview: Preview | None = None,
    ) -> list[Answer]:
        """``preview``, where given, fits a throwaway reward model on the labels so far plus
        the answers passed to it, leaving the run as it was: a source whose labels arrive
        slowly calls it while it waits, so each label is used within seconds."""
        raise NotImplementedError

    def round_segments(self, r: int, rolled: list[Segment]) -> list[Segment]:
        """The segments round ``r``'s labels are about (what ``collect`` was given)."""
        return rolled

    def labeller_weights(self) -> dict[int, float]:
        """The weight in the reward fit of each labeller's labels, asked afresh before
        every fit; a labeller not listed weighs 1 (a synthetic teacher has no id)."""
        return {}

    def state(self) -> dict[str, Any]:
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        """Called once at the start with the run's state (after its last complete round)."""


class TeacherLabels(LabelSource):
    """The in-process source: pairs chosen among the round's segments (where the reward
    ensemble disagrees most), labelled at once by a synthetic teacher. Pairs are asked
    until the round has its usable labels (a teacher that skips gets more pairs)."""

    def __init__(self, config: LearningSettings) -> None:
        from trainer.teachers import make_teacher

        self.config = config
        self.teacher = make_teacher(config.teacher, **config.teacher_params)

    def collect(
        self,
        r: int,
        segments: list[Segment],
        n: int,
        reward_model: Any,
        rng: np.random.Generator,
        preview: Preview | None = None,
    ) -> list[Answer]:
        cfg = self.config
        strategy = cfg.query_strategy if reward_model is not None else "uniform"
        # B-Pref's margin: the expected return of one segment under the current policy.
        self.teacher.set_margin(float(np.mean([s.true_return for s in segments])))
        pairs: list[tuple[int, int]] = []
        choices: list[str] = []
        while sum(c in USABLE_CHOICES for c in choices) < n:
            want = n - sum(c in USABLE_CHOICES for c in choices)
            new = choose_pairs(
                reward_model, segments, want, rng=rng, strategy=strategy, candidates_factor=cfg.candidates_factor,
                exclude=set(pairs),
            )  # fmt: skip
            if not new:
                break  # every pair of the round asked: the round goes on with what it has
            pairs += new
            choices += label_pairs(self.teacher, segments, new, rng)
        return [
            Answer(f"r{r:03d}_{i:03d}.npz", f"r{r:03d}_{j:03d}.npz", c, segments[i], segments[j])
            for (i, j), c in zip(pairs, choices)
        ]
