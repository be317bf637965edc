"""What has been labelled so far: every labelled segment and usable preference (what
the reward model fits), and how many labels a round may still ask for."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.choices import SLIGHT_TARGET, preference_target
from trainer.loop.sources import Answer
from trainer.types import Segment


def round_quota(schedule: list[int], r: int, used: int) -> int:
    """Usable labels round ``r`` asks for: its share of the budget, less whatever earlier
    rounds got beyond theirs (labellers answering at once can pass a round's quota), so
    the run never uses more than its budget."""
    over = max(0, used - sum(schedule[: r - 1]))
    return max(0, schedule[r - 1] - over)


@dataclass
class LabelledData:
    """Every labelled segment and usable preference so far (what the reward model fits)."""

    segments: list[Segment] = field(default_factory=list)
    index: dict[str, int] = field(default_factory=dict)  # segment file name → position
    prefs: list[tuple[int, int, float]] = field(default_factory=list)
    val_mask: list[bool] = field(default_factory=list)
    labellers: list[int | None] = field(default_factory=list)  # who gave each preference (None: a teacher)
    n_labels: int = 0
    n_usable: int = 0  # usable labels (left, right, equal) counted against the budget
    slight_target: float = SLIGHT_TARGET  # what a "slightly better" label teaches (slight_preference_target)

    def copy(self) -> LabelledData:
        """A copy that can take more labels without changing this one (segments shared)."""
        return LabelledData(
            list(self.segments),
            dict(self.index),
            list(self.prefs),
            list(self.val_mask),
            list(self.labellers),
            self.n_labels,
            self.n_usable,
            self.slight_target,
        )

    def _add_label(
        self,
        left: str,
        right: str,
        choice: str,
        is_val: bool,
        labeller_id: int | None = None,
        strength: str | None = None,
        stored: float | None = None,
    ) -> float | None:
        """``stored``: the target a saved label trained on (labels.csv), kept as it was."""
        self.n_labels += 1
        target = preference_target(
            choice, self.index[left], self.index[right], strength, slight_target=self.slight_target
        )
        if target is None:
            return None
        if stored is not None:
            target = (target[0], target[1], stored)
        self.n_usable += 1
        self.prefs.append(target)
        self.val_mask.append(is_val)
        self.labellers.append(labeller_id)
        return target[2]

    def weights(self, by_labeller: dict[int, float]) -> list[float]:
        """Each preference's weight in the fit: its labeller's, 1 for those not listed (a
        synthetic teacher). Where all weigh the same the fit takes the
        plain mean (``RewardModel.fit``)."""
        return [1.0 if who is None else float(by_labeller.get(who, 1.0)) for who in self.labellers]

    def round_segments(self, r: int) -> list[Segment]:
        """The labelled policy segments of round ``r``."""
        prefix = f"r{r:03d}_"
        return [
            self.segments[i]
            for name, i in self.index.items()
            if name.startswith(prefix) and name[len(prefix) :][:1].isdigit()
        ]

    def add_row(self, row: dict[str, str], segments_dir: Path) -> None:
        """Re-add one saved ``labels.csv`` row (on resume), with the target it trained on as
        written (a "slightly" label's soft one too, in a file begun before strengths were
        recorded)."""
        for name in (row["left"], row["right"]):
            if name not in self.index:
                self.index[name] = len(self.segments)
                self.segments.append(Segment.load(segments_dir / name))
        who = row.get("labeller_id")  # absent from files of older versions
        stored = row.get("target") or None
        self._add_label(
            row["left"],
            row["right"],
            row["choice"],
            row["is_val"] == "1",
            int(who) if who else None,
            row.get("strength") or None,
            float(stored) if stored is not None else None,
        )

    def add_answers(
        self,
        r: int,
        answers: Sequence[Answer],
        rng: np.random.Generator,
        val_fraction: float,
        segments_dir: Path,
    ) -> list[dict[str, Any]]:
        """Add a round's answers (saving segments not saved yet); returns the ``labels.csv`` rows.

        The validation rule, the one both paths follow: each label is held out with
        probability ``val_fraction``, drawn here from the round's generator in the order
        the labels came, once, and kept."""
        rows = []
        for answer in answers:
            segs = []
            for name, seg in ((answer.left, answer.left_segment), (answer.right, answer.right_segment)):
                if name not in self.index:
                    path = segments_dir / name
                    if seg is None:
                        seg = Segment.load(path)
                    elif not path.exists():
                        seg.save(path)
                    self.index[name] = len(self.segments)
                    self.segments.append(seg)
                segs.append(self.segments[self.index[name]])
            is_val = bool(rng.random() < val_fraction) if val_fraction > 0 else False
            target = self._add_label(
                answer.left, answer.right, answer.choice, is_val, answer.labeller_id, answer.strength
            )
            rows.append(
                {
                    "round": r,
                    "left": answer.left,
                    "right": answer.right,
                    "choice": answer.choice,
                    "target": "" if target is None else target,
                    "is_val": int(is_val),
                    "left_true_return": segs[0].true_return,
                    "right_true_return": segs[1].true_return,
                    "labeller_id": "" if answer.labeller_id is None else answer.labeller_id,
                    "strength": answer.strength or "",
                }
            )
        return rows
