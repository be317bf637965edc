"""Synthetic labellers: the B-Pref teachers (Lee et al. 2021, "B-Pref: Benchmarking
Preference-Based Reinforcement Learning").

A teacher looks at the true per-step rewards of the two segments of a pair and answers
with one of the choices a person can give (``app.contract.choices.CHOICES``). Every teacher is
one ``Teacher`` with B-Pref's five knobs; the named presets set one knob each, to the
values the B-Pref paper benchmarks:

==========  =================================  ==========================================
name        knob (B-Pref default)              behaviour
==========  =================================  ==========================================
oracle      none                               prefers the higher return; ties → equal
stoc        β = 1                              P(left) = σ(β·(R_left − R_right))
mistake     ε = 0.1                            the rational answer, flipped with prob. ε
skip        ε_skip = 0.1                       skip if max(R_left, R_right) ≤ ε_skip·margin
myopic      γ = 0.9                            step t weighs γ^(H−1−t): the end counts most
equal       ε_equal = 0.1                      equal if |R_left − R_right| < ε_equal·margin
==========  =================================  ==========================================

Three careless labellers, not B-Pref's, for crowd benchmarks (app/quality.py should flag
them): ``random`` (left or right at random, ``p_left`` = 0.5), ``left`` (always the
left clip, ``p_left`` = 1) and ``flipper`` (every answer the wrong way, ε = 1).

``margin`` follows B-Pref: the expected return of one segment under the current policy
(B-Pref uses mean episode return × segment length / episode length). Teachers with a
relative threshold need it set (``set_margin``) before labelling — the run loop sets it
each round from the round's segments. Absolute thresholds (``thres_skip``,
``thres_equal``) can be passed instead. The order of the rules is B-Pref's: skip first,
then the (myopic, possibly stochastic) rational answer, then the mistake flip, then the
"equal" override on the undiscounted returns.

Synthetic teachers never answer ``cant_tell``: B-Pref has no such answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from app.contract.choices import EQUAL, LEFT, RIGHT, SKIP

# B-Pref's published settings for its named teachers.
PRESETS: dict[str, dict[str, float]] = {
    "oracle": {},
    "stoc": {"beta": 1.0},
    "mistake": {"eps_mistake": 0.1},
    "skip": {"eps_skip": 0.1},
    "myopic": {"gamma": 0.9},
    "equal": {"eps_equal": 0.1},
    # Careless labellers (not B-Pref's): they do not look at the clips, or answer backwards.
    "random": {"p_left": 0.5},
    "left": {"p_left": 1.0},
    "flipper": {"eps_mistake": 1.0},
}


@dataclass
class Teacher:
    """A B-Pref scripted teacher. The default instance is the oracle.

    :param beta: Boltzmann rationality; ``None`` (or ≤ 0) answers deterministically.
    :param gamma: myopia; 1 weighs every step equally.
    :param eps_mistake: probability of flipping a left/right answer.
    :param eps_skip: skip threshold as a fraction of ``margin``.
    :param eps_equal: "equal" threshold as a fraction of ``margin``.
    :param thres_skip: absolute skip threshold (overrides ``eps_skip``).
    :param thres_equal: absolute "equal" threshold (overrides ``eps_equal``).
    :param p_left: answer left with this probability whatever the clips (a labeller who
        does not look); None: look.
    """

    name: str = "oracle"
    beta: float | None = None
    gamma: float = 1.0
    eps_mistake: float = 0.0
    eps_skip: float = 0.0
    eps_equal: float = 0.0
    thres_skip: float | None = None
    thres_equal: float | None = None
    p_left: float | None = None
    margin: float | None = field(default=None)

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"myopic gamma must be in (0, 1], got {self.gamma}")
        for knob in ("eps_mistake", "eps_skip", "eps_equal"):
            if getattr(self, knob) < 0:
                raise ValueError(f"{knob} must be ≥ 0, got {getattr(self, knob)}")
        if self.eps_mistake > 1:
            raise ValueError(f"eps_mistake is a probability, got {self.eps_mistake}")
        if self.p_left is not None and not 0.0 <= self.p_left <= 1.0:
            raise ValueError(f"p_left is a probability, got {self.p_left}")

    def set_margin(self, margin: float) -> None:
        """Set the expected segment return the relative thresholds scale with."""
        self.margin = float(margin)

    def _threshold(self, eps: float, absolute: float | None, what: str) -> float | None:
        if absolute is not None:
            return float(absolute)
        if eps <= 0:
            return None
        if self.margin is None:
            raise ValueError(
                f"the {self.name!r} teacher's {what} threshold is relative (eps_{what}={eps}): "
                "call teacher.set_margin(mean segment return) first, or pass thres_" + what
            )
        return eps * self.margin

    def skip_threshold(self) -> float | None:
        return self._threshold(self.eps_skip, self.thres_skip, "skip")

    def equal_threshold(self) -> float | None:
        return self._threshold(self.eps_equal, self.thres_equal, "equal")

    def prob_left(self, left_rewards: np.ndarray, right_rewards: np.ndarray) -> float:
        """P(answer = left) before the mistake flip: 1/0 when rational, σ(β·ΔR) when stochastic."""
        left = _weighted_return(left_rewards, self.gamma)
        right = _weighted_return(right_rewards, self.gamma)
        if self.beta is not None and self.beta > 0:
            z = self.beta * (left - right)
            return 1.0 / (1.0 + math.exp(-z)) if z >= -700 else 0.0
        # B-Pref's rational label prefers the second segment only when strictly better.
        return 0.0 if left < right else 1.0

    def label(self, left_rewards: np.ndarray, right_rewards: np.ndarray, rng: np.random.Generator) -> str:
        """The choice this teacher makes for a pair, given each segment's true rewards."""
        left_rewards = np.asarray(left_rewards, dtype=np.float64).reshape(-1)
        right_rewards = np.asarray(right_rewards, dtype=np.float64).reshape(-1)
        ret_l, ret_r = float(left_rewards.sum()), float(right_rewards.sum())
        skip = self.skip_threshold()
        if skip is not None and max(ret_l, ret_r) <= skip:
            return SKIP
        if self.p_left is not None:
            return LEFT if rng.random() < self.p_left else RIGHT
        p_left = self.prob_left(left_rewards, right_rewards)
        if self.beta is not None and self.beta > 0:
            choice = LEFT if rng.random() < p_left else RIGHT
        else:
            choice = LEFT if p_left >= 0.5 else RIGHT
            if ret_l == ret_r and self.gamma == 1.0:
                return EQUAL  # the oracle cannot prefer one of two identical returns
        if self.eps_mistake > 0 and rng.random() < self.eps_mistake:
            choice = RIGHT if choice == LEFT else LEFT
        equal = self.equal_threshold()
        if equal is not None and abs(ret_l - ret_r) < equal:
            return EQUAL
        return choice

    def config(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "margin"}


def _weighted_return(rewards: np.ndarray, gamma: float) -> float:
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if gamma == 1.0:
        return float(rewards.sum())
    horizon = len(rewards)
    weights = gamma ** np.arange(horizon - 1, -1, -1, dtype=np.float64)
    return float(np.dot(weights, rewards))


def make_teacher(name: str, **params: Any) -> Teacher:
    """A named B-Pref teacher with its published default, any knob overridable.

    ``make_teacher("mistake", eps_mistake=0.2)``; unknown names and knobs raise a
    ValueError that lists the valid ones.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown teacher {name!r}; choose one of {', '.join(PRESETS)}")
    allowed = {"beta", "gamma", "eps_mistake", "eps_skip", "eps_equal", "thres_skip", "thres_equal", "p_left", "margin"}
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(f"unknown teacher parameter(s) {sorted(unknown)}; valid: {sorted(allowed)}")
    return replace(Teacher(name=name, **PRESETS[name]), **params)
