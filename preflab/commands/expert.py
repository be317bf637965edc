"""``preflab expert``: train an expert (PPO, SAC or TD3) on an env's true reward and evaluate it.

The expert exists to produce demonstrations for behavioural cloning: ``trainer.experts``
trains it, ``trainer.demos`` collects them. Heavy imports (torch, SB3, MuJoCo) happen
inside the commands.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from preflab.commands._common import parse_key_values

expert_app = typer.Typer(
    help="Train and evaluate the experts (PPO, SAC, TD3) that demonstrations come from.", no_args_is_help=True
)


def register(app: typer.Typer) -> None:
    app.add_typer(expert_app, name="expert")


def _check_env_id(env_id: str) -> None:
    from app.contract.envs import env_problem

    if problem := env_problem(env_id):
        raise typer.BadParameter(problem, param_hint="--env")


@expert_app.command("train")
def train(
    env: Annotated[str, typer.Option("--env", help="Gymnasium env id, e.g. Hopper-v5.")],
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="Directory to write model.zip, expert.json, train_log.csv (+ vecnormalize.pkl for PPO)."
        ),
    ],
    steps: Annotated[
        int, typer.Option("--steps", min=1, help="Total env steps to train for (across resumes).")
    ] = 1_000_000,
    seed: Annotated[int, typer.Option("--seed", help="Seed for the algorithm and the training envs.")] = 0,
    algo: Annotated[
        str | None,
        typer.Option(
            "--algo",
            help="ppo, sac or td3. Default: the env's (sac for Humanoid-v5, ppo otherwise); on --resume, the run's.",
        ),
    ] = None,
    param: Annotated[
        list[str],
        typer.Option(
            "--param", help="Override one setting, KEY=VALUE with a JSON value (repeatable), e.g. learning_starts=1000."
        ),
    ] = [],
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from the newest checkpoint (same algorithm and settings).")
    ] = False,
    checkpoints: Annotated[
        Path | None, typer.Option("--checkpoints", help="Checkpoint directory (default OUT/checkpoints).")
    ] = None,
    checkpoint_every: Annotated[
        int, typer.Option("--checkpoint-every", min=1, help="Steps between checkpoints.")
    ] = 50_000,
    replay_buffer_checkpoint: Annotated[
        bool,
        typer.Option(
            "--replay-buffer-checkpoint/--no-replay-buffer-checkpoint",
            help="SAC/TD3: keep the replay buffer in the newest checkpoint (Humanoid, 1M transitions: 2.9 GB). "
            "Without it a resumed run refills the buffer with learning_starts steps before updating again.",
        ),
    ] = True,
    n_envs: Annotated[int, typer.Option("--n-envs", min=1, help="Parallel envs (in one process).")] = 1,
    eval_every: Annotated[
        int,
        typer.Option("--eval-every", min=0, help="Steps between evaluations logged to OUT/train_log.csv (0: none)."),
    ] = 25_000,
    eval_every_episodes: Annotated[
        int, typer.Option("--eval-every-episodes", min=1, help="Deterministic episodes per periodic evaluation.")
    ] = 5,
    final_model: Annotated[
        str | None,
        typer.Option(
            "--final-model", help="best (highest periodic eval; default for sac/td3) or last (default for ppo)."
        ),
    ] = None,
    eval_episodes: Annotated[
        int, typer.Option("--eval-episodes", min=1, help="Episodes for the final evaluation.")
    ] = 10,
    log_every: Annotated[int, typer.Option("--log-every", min=1, help="Steps between progress lines.")] = 10_000,
) -> None:
    """Train an expert on the env's true reward: PPO + VecNormalize, SAC or TD3 (resumable).

    SIGTERM or Ctrl-C writes a checkpoint and exits (code 130); continue with --resume.
    """
    _check_env_id(env)
    from trainer.experts import ALGOS, ExpertConfig, ExpertSettingsError, check_algo, latest_checkpoint, train_expert

    if algo is not None:
        try:
            algo = check_algo(algo)
        except ValueError:
            raise typer.BadParameter(
                f"unknown algorithm {algo!r}; use one of {', '.join(ALGOS)}", param_hint="--algo"
            ) from None
    if final_model is not None and final_model not in ("best", "last"):
        raise typer.BadParameter(f"{final_model!r}: use best or last", param_hint="--final-model")
    hyperparams = parse_key_values(param, "--param", example="learning_starts=1000")  # checked by ExpertConfig
    ckpt_dir = checkpoints if checkpoints is not None else out / "checkpoints"
    latest = latest_checkpoint(ckpt_dir)
    if resume and latest is None:
        raise typer.BadParameter(
            f"no checkpoint to resume from in {ckpt_dir}; run without --resume (or pass --checkpoints DIR)",
            param_hint="--resume",
        )
    if not resume and latest is not None:
        raise typer.BadParameter(
            f"{ckpt_dir} already holds checkpoints; add --resume to continue them, or pick another --checkpoints dir",
            param_hint="--resume",
        )
    if resume and latest is not None:
        run_algo = latest.state.get("algo", "ppo")
        if algo is not None and algo != run_algo:
            raise typer.BadParameter(
                f"the checkpoints in {ckpt_dir} are a {run_algo} run, not {algo}; resume with --algo {run_algo} "
                f"(or leave --algo out), or start a new run with another --checkpoints dir",
                param_hint="--algo",
            )
        if hyperparams:
            raise typer.BadParameter(
                "a resumed run keeps the settings it started with; drop --param (see the checkpoint's train_state.json)",
                param_hint="--param",
            )
    try:
        config = ExpertConfig(
            env_id=env,
            out_dir=out,
            total_timesteps=steps,
            seed=seed,
            algo=algo,
            checkpoint_dir=ckpt_dir,
            checkpoint_every=checkpoint_every,
            resume=resume,
            n_envs=n_envs,
            hyperparams=hyperparams,
            eval_episodes=eval_episodes,
            eval_every=eval_every,
            eval_every_episodes=eval_every_episodes,
            final_model=final_model,
            replay_buffer_checkpoints=replay_buffer_checkpoint,
            log_every=log_every,
        )
    except ExpertSettingsError as exc:
        raise typer.BadParameter(str(exc), param_hint="--param" if hyperparams else None) from None
    try:
        train_expert(config, log=lambda s: typer.echo(s), command=shlex.join(["preflab", *sys.argv[1:]]))
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except OSError as exc:
        from preflab.commands._common import exit_if_disk_full

        exit_if_disk_full(exc, ckpt_dir, "run the same command with --resume: it continues from the last checkpoint")
        raise


@expert_app.command("eval")
def evaluate(
    expert: Annotated[Path, typer.Option("--expert", help="Expert directory (from `preflab expert train`).")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes to run.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Episode i is reset with seed+i.")] = 1_000_000,
    stochastic: Annotated[bool, typer.Option("--stochastic", help="Sample actions instead of the mean.")] = False,
) -> None:
    """Run the expert and print its true return (mean ± std)."""
    import numpy as np

    from trainer.experts import evaluate_expert, read_expert_meta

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
