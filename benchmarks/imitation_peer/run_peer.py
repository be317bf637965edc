"""The `imitation` library's PreferenceComparisons as a peer for preflab's paper benchmark.

Run with the peer venv's python (``bash benchmarks/imitation_peer/setup.sh`` prints it)::

    benchmarks/imitation_peer/.venv/bin/python benchmarks/imitation_peer/run_peer.py \\
        --out benchmarks/out/peer/oracle_s0 --seed 0 --labels 500 --steps 1000000 \\
        --rounds 10 --teacher oracle --eval-episodes 10 --env Hopper-v5

What is the library's and what is preflab's:

- imitation's own pieces, wired as its ``train_preference_comparisons`` script does:
  ``BasicRewardNet`` (RunningNorm input) inside ``NormalizedRewardNet`` (RunningNorm
  output), SB3 PPO with the script's ``seals_hopper`` hyper-parameters (8 envs) and the
  library's ``normalize_running`` policy (a RunningNorm observation normaliser, as in its
  tutorial; ``--no-policy-norm`` drops it), ``AgentTrainer``,
  ``RandomFragmenter``, ``PreferenceModel``, ``BasicRewardTrainer`` (3 epochs) with the
  cross-entropy loss, and ``PreferenceComparisons.train`` with its hyperbolic comparison
  schedule and ``initial_comparison_frac`` 0.1 (both library defaults).
- preflab's (imported from the repo, two levels up): the synthetic teacher
  (``trainer.teachers.make_teacher``), the training env (``trainer.envs.training_env``:
  fixed 400-step horizon, termination off, a fallen Hopper earns 0), the fragment length
  (``trainer.envs.segment_steps``: 1.5 s) and the evaluation (``trainer.rollout.evaluate``
  on ``trainer.envs.evaluation_env``: true reward, termination on, 1000-step limit,
  deterministic actions, episode seeds 10 000 + i — preflab's EVAL_SEED).

imitation 1.0.1 pins gymnasium 0.29, which has no Hopper-v5. ``Hopper-v5`` is then
registered here as gymnasium 0.29's Hopper-v4 with v5's one reward change (the healthy
reward is paid only while healthy, so the step a Hopper falls on pays no +1): same
MuJoCo model, observation and dynamics, so the same env as preflab's (see README.md).

``imitation``'s loop runs ``num_iterations + 1`` passes (the first one gathers the
initial comparisons from the random policy and pre-trains the reward model 200× longer);
every pass trains the agent. metrics.csv therefore has rounds 0 (the random policy,
before anything) to ``--rounds + 1``. The ``total_timesteps`` handed to the library is
chosen so that its passes, each a whole number of 2048-step PPO rollouts, add up to the
smallest such total ≥ ``--steps`` (preflab's rounds round up to whole rollouts too);
handed ``--steps`` itself, the library would train one pass too many. ``env_steps`` is
PPO's own counter; the steps the library adds to sample fragments are not in it (as
preflab's segment roll-outs are not), they are in peer_rounds.csv.

An interrupted run is restarted from scratch: the library keeps no resumable state
(dataset, reward net, agent, RNGs, iteration). A finished run with the same settings is
left alone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Sequence

os.environ.setdefault("TQDM_DISABLE", "1")  # the reward trainer's progress bars

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium.envs.mujoco import hopper_v4  # noqa: E402
from imitation.algorithms import preference_comparisons as pc  # noqa: E402
from imitation.policies.base import NormalizeFeaturesExtractor  # noqa: E402
from imitation.rewards.reward_nets import BasicRewardNet, NormalizedRewardNet  # noqa: E402
from imitation.util import logger as imit_logger  # noqa: E402
from imitation.util import util as imit_util  # noqa: E402
from imitation.util.networks import RunningNorm  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.logger import KVWriter  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper  # noqa: E402

from trainer.envs import TRAINING_HORIZON, segment_steps, training_env  # noqa: E402
from app.contract.choices import EQUAL, LEFT, RIGHT, SKIP  # noqa: E402
from trainer.rollout import evaluate  # noqa: E402
from trainer.loop.evaluation import EVAL_SEED  # noqa: E402  (preflab's evaluation seeds)
from trainer.loop.rundir import METRIC_FIELDS, append_csv  # noqa: E402  (preflab's columns, CSV append)
from trainer.teachers import PRESETS, make_teacher  # noqa: E402

METHOD = "imitation"
PEER_FIELDS = [
    "round",
    "iteration",
    "comparisons",
    "left",
    "right",
    "equal",
    "skip",
    "reward_train_accuracy",
    "ppo_steps",
    "sampling_env_steps",
]
TARGETS = {LEFT: 1.0, RIGHT: 0.0, EQUAL: 0.5}  # P(left fragment preferred); skip: dropped

# imitation's train_preference_comparisons config, named config `seals_hopper`
# (PPO hyper-parameters tuned for Hopper; 2048 transitions per update over the envs).
PPO_ROLLOUT = 2048
PPO_KWARGS: dict[str, Any] = {
    "batch_size": 512,
    "clip_range": 0.1,
    "ent_coef": 0.0010159833764878474,
    "gae_lambda": 0.98,
    "gamma": 0.995,
    "learning_rate": 0.0003904770450788824,
    "max_grad_norm": 0.9,
    "n_epochs": 20,
    "vf_coef": 0.20315938606555833,
}
POLICY_LAYERS = [64, 64]
REWARD_EPOCHS = 3  # the script's reward_trainer_kwargs
INITIAL_COMPARISON_FRAC = 0.1  # library default
QUERY_SCHEDULE = "hyperbolic"  # library default


# --------------------------------------------------------------------------- the env
class HopperV5Reward(hopper_v4.HopperEnv):
    """Hopper-v4 with Hopper-v5's reward: the healthy reward only while healthy.

    That is the one change v5 made to Hopper's reward, observation or dynamics (v5's other
    changes are new constructor arguments and info keys). With termination on it differs
    from v4 only on the step the Hopper falls on, which v4 pays +1.
    """

    @property
    def healthy_reward(self) -> float:
        return float(self.is_healthy) * self._healthy_reward


def ensure_env(env_id: str) -> str:
    """Make ``env_id`` available; returns how (for config.json)."""
    if env_id in gym.registry:
        return f"gymnasium {gym.__version__} {env_id}"
    if env_id == "Hopper-v5":
        gym.register(id="Hopper-v5", entry_point=HopperV5Reward, max_episode_steps=1000, reward_threshold=3800.0)
        return f"gymnasium {gym.__version__} Hopper-v4 with Hopper-v5's healthy reward, registered as Hopper-v5"
    raise SystemExit(
        f"error: --env {env_id!r} is not in gymnasium {gym.__version__} (imitation's pin); "
        "use Hopper-v5 (provided here) or a -v4 MuJoCo id"
    )


class _DropStepInfo(gym.Wrapper):
    """Empties the per-step info dict (as preflab's PPO envs do): the library stores every
    transition's info in its trajectory buffer, and nothing here reads them."""

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated, {}


class CountingVecEnv(VecEnvWrapper):
    """Counts every env step: PPO's and those the library adds to sample fragments."""

    def __init__(self, venv: Any) -> None:
        super().__init__(venv)
        self.steps = 0

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        self.steps += self.num_envs
        return self.venv.step_wait()


def make_training_venv(env_id: str, n_envs: int, seed: int, horizon: int) -> CountingVecEnv:
    venv = DummyVecEnv([lambda: Monitor(_DropStepInfo(training_env(env_id, horizon=horizon))) for _ in range(n_envs)])
    venv.seed(seed)
    return CountingVecEnv(venv)


# --------------------------------------------------------------------------- the teacher
class TeacherGatherer(pc.PreferenceGatherer):
    """Labels fragment pairs with preflab's synthetic teacher, from their true rewards.

    The first fragment of a pair is the "left" clip. The teacher's margin is set, as
    preflab's run loop does, to the mean true return of the fragments being labelled.
    A skip becomes NaN and is dropped by ``UsablePreferenceDataset``.
    """

    def __init__(self, teacher: Any, rng: np.random.Generator, custom_logger: Any = None) -> None:
        super().__init__(custom_logger=custom_logger)
        self.teacher = teacher
        self.rng = rng
        self.last_fragments: Sequence[Any] = []
        self.last_choices: list[str] = []
        self.n_labels = 0

    def __call__(self, fragment_pairs: Sequence[Any]) -> np.ndarray:
        returns = [float(np.sum(f.rews)) for pair in fragment_pairs for f in pair]
        self.teacher.set_margin(float(np.mean(returns)))
        choices = [self.teacher.label(f1.rews, f2.rews, self.rng) for f1, f2 in fragment_pairs]
        self.last_fragments, self.last_choices = fragment_pairs, choices
        self.n_labels += len(choices)
        return np.array([TARGETS.get(c, np.nan) for c in choices], dtype=np.float32)


class UsablePreferenceDataset(pc.PreferenceDataset):
    """imitation's dataset, keeping only pairs whose preference is a number (not a skip)."""

    def push(self, fragments: Sequence[Any], preferences: np.ndarray) -> None:
        keep = ~np.isnan(preferences)
        if keep.any():
            super().push([f for f, k in zip(fragments, keep) if k], preferences[keep])
        if len(self) == 0:
            raise RuntimeError(
                "no usable comparison yet: the teacher skipped every pair; check its thresholds"
            )


class LastDump(KVWriter):
    """Keeps what the library's logger dumped last (it clears its values on dump)."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.values = dict(key_values)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- budgets
def comparison_schedule(total: int, rounds: int) -> list[int]:
    """The comparisons of each library pass, computed as ``PreferenceComparisons.train`` does."""
    initial = int(total * INITIAL_COMPARISON_FRAC)
    probs = np.vectorize(pc.QUERY_SCHEDULES[QUERY_SCHEDULE])(np.linspace(0, 1, rounds))
    probs = probs / np.sum(probs)
    return [initial] + imit_util.oric(probs * (total - initial)).tolist()


def library_timesteps(steps: int, rounds: int, rollout: int = PPO_ROLLOUT) -> tuple[int, list[int]]:
    """``total_timesteps`` for ``PreferenceComparisons.train``, and the PPO steps of each pass.

    The library trains ``T // R`` steps in each of its R+1 passes, plus ``T % R`` more in
    pass R-1, and SB3 rounds each pass up to whole rollouts of ``rollout`` steps. So the
    reachable totals are (R+1)·k rollouts, or one rollout more (a remainder of 1 step on
    pass R-1, when R ≥ 2). This picks the smallest reachable total ≥ ``steps``, as
    preflab's rounds also round up to whole rollouts.
    """
    per_pass = max(1, math.ceil(steps / ((rounds + 1) * rollout)))
    extra = rounds >= 2 and per_pass > 1 and ((rounds + 1) * (per_pass - 1) + 1) * rollout >= steps
    if extra:
        per_pass -= 1
    passes = [per_pass * rollout] * (rounds + 1)
    if extra:
        passes[rounds - 1] += rollout
    return per_pass * rollout * rounds + int(extra), passes


# --------------------------------------------------------------------------- output
def write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def prepare_out(out: Path, settings: dict[str, Any]) -> bool:
    """Check ``out`` against ``settings``; False if it already holds this finished run.

    A partial run with the same settings is deleted (it restarts); other settings stop
    with an error, so no result is overwritten.
    """
    config_path, state_path = out / "config.json", out / "state.json"
    settings = json.loads(json.dumps(settings))  # as it reads back from config.json
    if config_path.exists():
        saved = json.loads(config_path.read_text()).get("settings")
        if saved != settings:
            diff = sorted(k for k in set(saved or {}) | set(settings) if (saved or {}).get(k) != settings.get(k))
            raise SystemExit(
                f"error: {out} holds a run with other settings (differs in: {', '.join(diff)}); "
                "pass a new --out, or rerun with the same settings"
            )
        if state_path.exists() and json.loads(state_path.read_text()).get("done"):
            return False
        print(f"{out}: an unfinished run with these settings; restarting it from scratch", flush=True)
    elif (out / "metrics.csv").exists():
        raise SystemExit(f"error: {out} holds metrics.csv but no config.json; pass a new --out")
    for name in ("metrics.csv", "peer_rounds.csv", "state.json", "state.json.tmp"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "imitation_log", ignore_errors=True)
    return True


def versions() -> dict[str, str]:
    names = ["imitation", "stable-baselines3", "gymnasium", "torch", "mujoco", "numpy"]
    return {n: metadata.version(n) for n in names} | {"python": sys.version.split()[0]}


def return_corr(reward_net: Any, fragment_pairs: Sequence[Any]) -> float | str:
    """Pearson r between the learned reward's sum and the true return over the fragments."""
    learned, true = [], []
    for pair in fragment_pairs:
        for f in pair:
            done = np.zeros(len(f.acts), dtype=bool)
            learned.append(float(np.sum(reward_net.predict(f.obs[:-1], f.acts, f.obs[1:], done))))
            true.append(float(np.sum(f.rews)))
    if len(true) < 2 or np.std(learned) == 0 or np.std(true) == 0:
        return ""
    return float(np.corrcoef(learned, true)[0, 1])


# --------------------------------------------------------------------------- the run
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="run directory (metrics.csv, config.json, state.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--labels", type=int, default=500, help="comparisons in total")
    p.add_argument("--steps", type=int, default=1_000_000, help="PPO env steps in total")
    p.add_argument("--rounds", type=int, default=10, help="imitation's num_iterations")
    p.add_argument("--teacher", default="oracle", choices=sorted(PRESETS), help="preflab's synthetic teacher")
    p.add_argument("--eps-mistake", type=float, default=None, help="mistake teacher's flip probability (default 0.1)")
    p.add_argument("--beta", type=float, default=None, help="stoc teacher's rationality (default 1)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--n-envs", type=int, default=8, help="PPO envs (stepped in one process)")
    p.add_argument("--horizon", type=int, default=TRAINING_HORIZON, help="training episode length (preflab's)")
    p.add_argument(
        "--no-policy-norm",
        action="store_true",
        help="drop the policy's RunningNorm observation normaliser (the library's normalize_running policy config)",
    )
    args = p.parse_args(argv)
    problems = []
    if args.rounds < 1:
        problems.append("--rounds must be at least 1")
    if args.eval_episodes < 1:
        problems.append("--eval-episodes must be at least 1")
    if args.n_envs < 1 or PPO_ROLLOUT % args.n_envs:
        problems.append(f"--n-envs must divide {PPO_ROLLOUT} (PPO's transitions per update)")
    if args.eps_mistake is not None and args.teacher != "mistake":
        problems.append("--eps-mistake only applies to --teacher mistake")
    if args.beta is not None and args.teacher != "stoc":
        problems.append("--beta only applies to --teacher stoc")
    if args.rounds >= 1 and args.labels >= 1:
        schedule = comparison_schedule(args.labels, args.rounds)
        if min(schedule) < 1:
            problems.append(
                f"--labels {args.labels} is too few for --rounds {args.rounds}: imitation's schedule gives "
                f"{schedule} comparisons per pass and every pass needs at least one (use --labels >= 10)"
            )
    else:
        problems.append("--labels must be at least 1")
    if args.steps < 1:
        problems.append("--steps must be at least 1")
    if problems:
        p.error("; ".join(problems))
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    env_source = ensure_env(args.env)
    teacher_params = {k: v for k, v in (("eps_mistake", args.eps_mistake), ("beta", args.beta)) if v is not None}
    teacher = make_teacher(args.teacher, **teacher_params)
    seg_len = segment_steps(args.env)
    schedule = comparison_schedule(args.labels, args.rounds)
    total_timesteps, ppo_passes = library_timesteps(args.steps, args.rounds)
    settings = {
        "env": args.env,
        "seed": args.seed,
        "labels": args.labels,
        "steps": args.steps,
        "rounds": args.rounds,
        "teacher": args.teacher,
        "teacher_params": teacher.config(),
        "eval_episodes": args.eval_episodes,
        "n_envs": args.n_envs,
        "horizon": args.horizon,
        "policy_norm": not args.no_policy_norm,
    }
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if not prepare_out(out, settings):
        print(f"{out}: this run is already complete", flush=True)
        return 0

    policy_kwargs: dict[str, Any] = {
        "activation_fn": torch.nn.ReLU,
        "net_arch": {"pi": POLICY_LAYERS, "vf": POLICY_LAYERS},
    }
    if not args.no_policy_norm:
        policy_kwargs |= {
            "features_extractor_class": NormalizeFeaturesExtractor,
            "features_extractor_kwargs": {"normalize_class": RunningNorm},
        }
    ppo_kwargs = dict(PPO_KWARGS, n_steps=PPO_ROLLOUT // args.n_envs)
    clock = time.perf_counter()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    logger = imit_logger.configure(out / "imitation_log", ["log", "csv"])
    last_dump = LastDump()
    logger.default_logger.output_formats.append(last_dump)

    venv = make_training_venv(args.env, args.n_envs, args.seed, args.horizon)
    reward_net = NormalizedRewardNet(
        BasicRewardNet(venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm), RunningNorm
    )
    agent = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs, **ppo_kwargs)
    agent_trainer = pc.AgentTrainer(
        algorithm=agent, reward_fn=reward_net, venv=venv, rng=rng, exploration_frac=0.0, custom_logger=logger
    )
    gatherer = TeacherGatherer(teacher, np.random.default_rng([args.seed, 1]), custom_logger=logger)
    preference_model = pc.PreferenceModel(reward_net)
    reward_trainer = pc.BasicRewardTrainer(
        preference_model, pc.CrossEntropyRewardLoss(), rng=rng, epochs=REWARD_EPOCHS, custom_logger=logger
    )
    trainer = pc.PreferenceComparisons(
        agent_trainer,
        reward_net,
        num_iterations=args.rounds,
        fragmenter=pc.RandomFragmenter(rng=rng, warning_threshold=0, custom_logger=logger),
        preference_gatherer=gatherer,
        reward_trainer=reward_trainer,
        fragment_length=seg_len,
        transition_oversampling=1,
        initial_comparison_frac=INITIAL_COMPARISON_FRAC,
        custom_logger=logger,
        allow_variable_horizon=False,
        query_schedule=QUERY_SCHEDULE,
    )
    trainer.dataset = UsablePreferenceDataset()
    write_json_atomic(
        out / "config.json",
        {
            "settings": settings,
            "method": METHOD,
            "versions": versions(),
            "env_source": env_source,
            "training_env": f"trainer.envs.training_env: {args.horizon}-step episodes, termination off, fallen reward 0",
            "evaluation": f"trainer.rollout.evaluate: true env, deterministic, seeds {EVAL_SEED}+i",
            "fragment_length": seg_len,
            "comparison_schedule": schedule,
            "library_total_timesteps": total_timesteps,
            "ppo_steps_per_pass": ppo_passes,
            "ppo_steps_total": sum(ppo_passes),
            "ppo": {"policy": "MlpPolicy", "net_arch": POLICY_LAYERS, "activation": "ReLU", **ppo_kwargs},
            "policy_obs_norm": "RunningNorm (NormalizeFeaturesExtractor)" if not args.no_policy_norm else None,
            "reward_net": "NormalizedRewardNet(BasicRewardNet(hid_sizes=(32, 32), RunningNorm input), RunningNorm)",
            "reward_trainer": {
                "class": type(reward_trainer).__name__,
                "epochs": reward_trainer.epochs,
                "batch_size": reward_trainer.batch_size,
                "lr": reward_trainer.optim.param_groups[0]["lr"],
            },
            "preference_comparisons": {
                "num_iterations": args.rounds,
                "initial_comparison_frac": INITIAL_COMPARISON_FRAC,
                "initial_epoch_multiplier": trainer.initial_epoch_multiplier,
                "query_schedule": QUERY_SCHEDULE,
                "transition_oversampling": 1,
                "exploration_frac": 0.0,
                "fragmenter": "RandomFragmenter",
            },
            "skip_labels": "dropped (not trained on, counted in labels, not in usable_labels)",
        },
    )
    write_json_atomic(out / "state.json", {"completed_round": -1, "done": False})

    def evaluate_row(r: int) -> dict[str, Any]:
        mean, std = evaluate(agent, args.env, args.eval_episodes, EVAL_SEED, deterministic=True)
        return {
            "round": r,
            "method": METHOD,
            "env_steps": int(agent.num_timesteps),
            "labels": gatherer.n_labels,
            "usable_labels": len(trainer.dataset),
            "true_return_mean": mean,
            "true_return_std": std,
        }

    row = evaluate_row(0) | {"wall_time_s": time.perf_counter() - clock}
    append_csv(out / "metrics.csv", METRIC_FIELDS, [row])
    write_json_atomic(out / "state.json", {"completed_round": 0, "done": False})
    print(f"round 0: true return {row['true_return_mean']:.1f} ± {row['true_return_std']:.1f}", flush=True)
    before = {"ppo": 0, "sampling": 0}  # counters at the end of the previous pass

    def after_pass(iteration: int) -> None:
        r = iteration + 1
        fragments, choices = gatherer.last_fragments, gatherer.last_choices
        row = evaluate_row(r)
        row.update(
            train_loss=last_dump.values.get("reward/final/train/loss", ""),
            return_corr=return_corr(reward_net, fragments),
            segment_true_return_mean=float(np.mean([np.sum(f.rews) for pair in fragments for f in pair])),
            wall_time_s=time.perf_counter() - clock,
        )
        append_csv(out / "metrics.csv", METRIC_FIELDS, [row])
        counts = {c: choices.count(c) for c in (LEFT, RIGHT, EQUAL, SKIP)}
        append_csv(
            out / "peer_rounds.csv",
            PEER_FIELDS,
            [{
                "round": r,
                "iteration": iteration,
                "comparisons": len(choices),
                **counts,
                "reward_train_accuracy": last_dump.values.get("reward/final/train/accuracy", ""),
                "ppo_steps": agent.num_timesteps - before["ppo"],
                "sampling_env_steps": venv.steps - agent.num_timesteps - before["sampling"],
            }],
        )
        before.update(ppo=agent.num_timesteps, sampling=venv.steps - agent.num_timesteps)
        write_json_atomic(out / "state.json", {"completed_round": r, "done": False})
        print(
            f"round {r}: {row['env_steps']} steps, {row['labels']} labels {counts}, "
            f"true return {row['true_return_mean']:.1f} ± {row['true_return_std']:.1f}, "
            f"reward loss {row['train_loss']}, corr {row['return_corr']} ({row['wall_time_s']:.0f}s)",
            flush=True,
        )

    trainer.train(total_timesteps=total_timesteps, total_comparisons=args.labels, callback=after_pass)
    if agent.num_timesteps != sum(ppo_passes):
        print(f"warning: PPO ran {agent.num_timesteps} steps, not the planned {sum(ppo_passes)}", flush=True)
    venv.close()
    logger.close()
    last_round = args.rounds + 1
    write_json_atomic(out / "state.json", {"completed_round": last_round, "done": True})
    print(f"done: {out / 'metrics.csv'} ({time.perf_counter() - clock:.0f}s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
