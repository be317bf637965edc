"""How a policy is judged: its true return over fixed evaluation episodes, and that
return normalised between a random policy (0) and the demonstrator (1)."""

from __future__ import annotations

from typing import Any

# Every evaluation uses the same episode seeds, so rounds differ only by the policy.
EVAL_SEED = 10_000


def normalized_return(mean: float, expert: float | None, random: float | None) -> float | str:
    """(R − R_random) / (R_expert − R_random): 0 is a random policy, 1 the demonstrator.
    Empty when the expert's return is unknown."""
    if expert is None:
        return ""
    base = random or 0.0
    return (mean - base) / (expert - base) if expert != base else ""


def evaluate_bundle(bundle: Any, env_id: str, n_episodes: int, seed: int) -> tuple[float, float]:
    """True return (mean, std) of the bundle's deterministic policy on the true env."""
    from trainer.rollout import evaluate

    return evaluate(bundle.model, env_id, n_episodes, seed, obs_normalizer=bundle.vecnorm, deterministic=True)
