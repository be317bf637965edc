"""The pick of the policy to ship, without the true reward: every round's checkpoint
scored by the final reward model over whole deterministic episodes (``selection.json``)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.contract.settings import LearningSettings
from trainer.files import atomic_write_bytes
from trainer.loop.evaluation import EVAL_SEED, evaluate_bundle, normalized_return
from trainer.loop.rundir import SELECTION_FILE, STATE_FILE
from trainer.types import Segment

# Roll-outs that pick a run's policy by the learned reward use their own episode seeds.
SELECT_SEED = 20_000


def ppo_reward_returns(model: Any, segments: Sequence[Segment], *, fallen_reward: float | None) -> np.ndarray:
    """(S,) each segment's return under the reward PPO trains on: the model's normalised
    step reward, and ``fallen_reward`` (when not None) on every step from the one the true
    env would have ended the episode on (``Segment.meta["fell_at"]``, written by
    ``trainer.rollout``)."""
    out = np.empty(len(segments))
    for i, seg in enumerate(segments):
        r = model.step_rewards(seg.obs, seg.actions, normalized=True)
        fell_at = seg.meta.get("fell_at")
        if fallen_reward is not None and fell_at is not None:
            r[int(fell_at) :] = fallen_reward
        out[i] = float(np.sum(r))
    return out


def whole_episodes(bundle: Any, env_id: str, n_episodes: int, *, seed: int, steps: int) -> list[Segment]:
    """``n_episodes`` deterministic training-env episodes of ``steps`` steps (falls
    included, each marked ``fell_at``), episode k's seed drawn from ``seed``: what a
    policy is judged on when one is picked without the true reward."""
    from trainer.rollout import collect_segments

    return collect_segments(
        bundle.model, env_id, n_episodes, seed=seed, obs_normalizer=bundle.vecnorm, deterministic=True,
        seg_len=steps, horizon=steps,
    )  # fmt: skip


def ppo_pick_differs(config: LearningSettings) -> bool:
    """Whether the reward PPO saw can rank checkpoints otherwise than the model's raw
    return does: with the same horizon for every episode, normalising alone cannot."""
    return config.fallen_learned_reward is not None


def true_episode_steps(env_id: str) -> int | None:
    """The true env's time limit (1,000 steps on Hopper-v5): the episodes returns are
    reported on, and what a shipped policy has to stay up for."""
    import gymnasium as gym

    return gym.spec(env_id).max_episode_steps


def pick_episode_steps(env_id: str, horizon: int) -> int:
    """How long a pick's episodes run: the true env's time limit, at least ``horizon``."""
    return max(horizon, true_episode_steps(env_id) or horizon)


def selection_missing(out: str | Path, config: LearningSettings) -> bool:
    """A finished preference run's choice of policy is not (fully) made: no
    ``selection.json``, or one from before the pick by PPO's reward where that pick
    can differ. Either is made only where every round's policy is here to replay."""
    out = Path(out)
    path = out / SELECTION_FILE
    if path.exists():
        if not ppo_pick_differs(config):
            return False
        try:
            pick = json.loads(path.read_text()).get("ppo_reward_pick")
            if pick and pick.get("episode_steps") == true_episode_steps(config.env_id):
                return False
        except (OSError, ValueError, AttributeError):
            pass
        last = config.rounds
        ckpts = out / "checkpoints"
        return all((ckpts / f"round_{r:03d}" / "policy.zip").exists() for r in range(last + 1))
    return True


def select_by_learned_reward(
    out: str | Path, config: LearningSettings, *, n_episodes: int = 5, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Pick the run's policy without the true reward: every round's checkpoint plays
    ``n_episodes`` deterministic training-env episodes (the fixed horizon, falls
    included), the final reward model scores them, and the best-scoring checkpoint is
    evaluated on the true env like the rounds were. Writes ``selection.json``.

    Two scores: the model's raw return over each episode's first training-horizon steps
    (``scores``, ``round``) and, where they can differ
    (``ppo_pick_differs``), the return under the reward PPO trained on over the true
    env's whole time limit (``ppo_reward_pick``): after a fall that reward is
    ``fallen_learned_reward``, where the raw model guesses at states no label was about
    (no segment after a fall is labelled), so a checkpoint that falls scores what PPO was
    told such steps are worth; and the episodes run as long as the evaluation's, since a
    policy can stay up for the 400 training steps and fall before 1,000."""
    from trainer.ppo import load_bundle
    from trainer.reward_model import RewardModel

    out = Path(out)
    ckpts = out / "checkpoints"
    state = json.loads((out / STATE_FILE).read_text())
    last = int(state["completed_round"])
    model = RewardModel.load(ckpts / f"round_{last:03d}" / "reward_model")
    scores: list[float] = []
    ppo_scores: list[float] = []
    falls: list[int] = []
    both = ppo_pick_differs(config)
    for r in range(last + 1):
        bundle = load_bundle(ckpts / f"round_{r:03d}", config.env_id, seed=SELECT_SEED)
        horizon = bundle.config.horizon
        # The same deterministic episodes, run on to the true limit: their first `horizon`
        # steps are the training-horizon episodes the raw pick has always scored.
        steps = pick_episode_steps(config.env_id, horizon) if both else horizon
        episodes = whole_episodes(bundle, config.env_id, n_episodes, seed=SELECT_SEED + r, steps=steps)
        bundle.close()
        heads = [replace(e, obs=e.obs[:horizon], actions=e.actions[:horizon]) for e in episodes]
        scores.append(float(np.mean(model.predicted_returns(heads))))
        if both:
            ppo_scores.append(
                float(np.mean(ppo_reward_returns(model, episodes, fallen_reward=config.fallen_learned_reward)))
            )
            falls.append(sum("fell_at" in e.meta for e in episodes))
    expert, rand = state.get("expert_return"), state.get("random_return")
    evaluated: dict[int, tuple[float, float]] = {}

    def evaluate_round(r: int) -> tuple[float, float]:
        if r not in evaluated:
            bundle = load_bundle(ckpts / f"round_{r:03d}", config.env_id, seed=SELECT_SEED)
            evaluated[r] = evaluate_bundle(bundle, config.env_id, config.eval_episodes, seed=EVAL_SEED)
            bundle.close()
        return evaluated[r]

    best = int(np.argmax(scores))
    mean, std = evaluate_round(best)
    result: dict[str, Any] = {
        "round": best,
        "scores": scores,
        "true_return_mean": mean,
        "true_return_std": std,
        "normalized_return": normalized_return(mean, expert, rand),
        "reward_model_round": last,
        "episodes_per_round": n_episodes,
    }
    if both:
        ppo_best = int(np.argmax(ppo_scores))
        p_mean, p_std = evaluate_round(ppo_best)
        result["ppo_reward_pick"] = {
            "round": ppo_best,
            "scores": ppo_scores,
            "true_return_mean": p_mean,
            "true_return_std": p_std,
            "normalized_return": normalized_return(p_mean, expert, rand),
            "episode_steps": steps,
            "falls_per_round": falls,
        }
        log(f"by the reward PPO trained on: round {ppo_best}'s policy, true return {p_mean:.1f} ± {p_std:.1f}")
    atomic_write_bytes(out / SELECTION_FILE, json.dumps(result, indent=2).encode())
    log(f"selected round {best}'s policy by the learned reward: true return {mean:.1f} ± {std:.1f}")
    return result
