"""``preflab expert``: train a PPO expert on an env's true reward and evaluate it.

The expert exists to produce demonstrations for behavioural cloning; see
``trainer.demos``. Heavy imports (torch, SB3, MuJoCo) happen inside the commands.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

expert_app = typer.Typer(help="Train and evaluate the PPO experts that demonstrations come from.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(expert_app, name="expert")


def _check_env_id(env_id: str) -> None:
    import gymnasium as gym

    if env_id not in gym.registry:
        near = sorted(k for k in gym.registry if k.split("-")[0].lower() == env_id.split("-")[0].lower())
        hint = f" Did you mean {', '.join(near)}?" if near else " Use a gymnasium id such as Hopper-v5."
        raise typer.BadParameter(f"unknown gymnasium env id {env_id!r}.{hint}", param_hint="--env")


@expert_app.command("train")
def train(
    env: Annotated[str, typer.Option("--env", help="Gymnasium env id, e.g. Hopper-v5.")],
    out: Annotated[Path, typer.Option("--out", help="Directory to write model.zip, vecnormalize.pkl, expert.json.")],
    steps: Annotated[int, typer.Option("--steps", min=1, help="Total env steps to train for (across resumes).")] = 1_000_000,
    seed: Annotated[int, typer.Option("--seed", help="Seed for PPO and the training envs.")] = 0,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the newest checkpoint.")] = False,
    checkpoints: Annotated[
        Optional[Path], typer.Option("--checkpoints", help="Checkpoint directory (default OUT/checkpoints).")
    ] = None,
    checkpoint_every: Annotated[int, typer.Option("--checkpoint-every", min=1, help="Steps between checkpoints.")] = 50_000,
    n_envs: Annotated[int, typer.Option("--n-envs", min=1, help="Parallel envs (in one process).")] = 1,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", min=1, help="Episodes for the final evaluation.")] = 10,
    log_every: Annotated[int, typer.Option("--log-every", min=1, help="Steps between progress lines.")] = 10_000,
) -> None:
    """Train a PPO + VecNormalize expert on the env's true reward (resumable)."""
    _check_env_id(env)
    from trainer.demos import latest_checkpoint, train_expert

    ckpt_dir = checkpoints if checkpoints is not None else out / "checkpoints"
    if resume and latest_checkpoint(ckpt_dir) is None:
        raise typer.BadParameter(
            f"no checkpoint to resume from in {ckpt_dir}; run without --resume (or pass --checkpoints DIR)",
            param_hint="--resume",
        )
    if not resume and latest_checkpoint(ckpt_dir) is not None:
        raise typer.BadParameter(
            f"{ckpt_dir} already holds checkpoints; add --resume to continue them, or pick another --checkpoints dir",
            param_hint="--resume",
        )
    try:
        train_expert(
            env,
            out,
            steps,
            seed,
            checkpoint_dir=ckpt_dir,
            checkpoint_every=checkpoint_every,
            resume=resume,
            n_envs=n_envs,
            eval_episodes=eval_episodes,
            log_every=log_every,
            log=lambda s: typer.echo(s),
            command=shlex.join(["preflab", *sys.argv[1:]]),
        )
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc


@expert_app.command("eval")
def evaluate(
    expert: Annotated[Path, typer.Option("--expert", help="Expert directory (from `preflab expert train`).")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes to run.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Episode i is reset with seed+i.")] = 1_000_000,
    stochastic: Annotated[bool, typer.Option("--stochastic", help="Sample actions instead of the mean.")] = False,
) -> None:
    """Run the expert and print its true return (mean ± std)."""
    import numpy as np

    from trainer.demos import evaluate_expert, read_expert_meta

    try:
        meta = read_expert_meta(expert)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="--expert") from exc
    returns, lengths = evaluate_expert(expert, episodes, seed=seed, deterministic=not stochastic)
    for i, (r, n) in enumerate(zip(returns, lengths)):
        typer.echo(f"episode {i:3d}: return {r:9.1f}  length {n}")
    typer.echo(
        f"{meta['env_id']} expert ({meta.get('timesteps', '?')} steps): return {np.mean(returns):.1f} ± "
        f"{np.std(returns):.1f} over {episodes} {'stochastic' if stochastic else 'deterministic'} episodes"
    )
