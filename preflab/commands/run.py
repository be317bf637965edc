"""``preflab run``: the whole BC + preference loop in one process, labelled by a synthetic
teacher, no database. Heavy imports happen inside the command."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from trainer.defaults import (
    LEARNED,
    PRODUCT_PPO_LR,
    fallen_reward_setting,
    first_round_share_setting,
    lr_anneal_setting,
    product_setting,
)

from preflab.commands._common import number, parse_key_values


def _fallen_reward(raw: str | None) -> float | str | None:
    """``--fallen-reward``: a number, or ``learned``; anything else is refused."""
    if raw is None or raw == LEARNED:
        return raw
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not math.isfinite(value):
        raise typer.BadParameter(f"{raw!r} is neither a finite number nor '{LEARNED}'", param_hint="--fallen-reward")
    return value


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run(
        out: Annotated[Path, typer.Option("--out", help="Run directory: metrics.csv, labels, checkpoints (resumes if it exists).")],
        env: Annotated[str, typer.Option("--env", help="Gymnasium MuJoCo env id.")] = "Hopper-v5",
        demos: Annotated[
            Optional[Path], typer.Option("--demos", help="Demo file (.npz); default: the bundled demos of --env.")
        ] = None,
        teacher: Annotated[
            str, typer.Option("--teacher", help="Synthetic labeller: oracle, stoc, mistake, skip, myopic, equal.")
        ] = "oracle",
        teacher_param: Annotated[
            list[str], typer.Option("--teacher-param", help="Override a teacher knob, KEY=VALUE (repeatable).")
        ] = [],
        labels: Annotated[int, typer.Option("--labels", min=1, help="Preference labels in total.")] = 500,
        steps: Annotated[int, typer.Option("--steps", min=1, help="PPO env steps in total.")] = 1_000_000,
        rounds: Annotated[int, typer.Option("--rounds", min=1, help="Label → reward fit → PPO rounds.")] = 10,
        seed: Annotated[int, typer.Option("--seed")] = 0,
        method: Annotated[
            str, typer.Option("--method", help="bc_pref | pref_only | bc_only | true_reward.")
        ] = "bc_pref",
        demo_episodes: Annotated[
            int, typer.Option("--demo-episodes", min=0, help="Whole demo episodes kept, drawn by seed (0: all).")
        ] = 0,
        n_demo_segments: Annotated[
            int, typer.Option("--n-demo-segments", min=0, help="Demo windows BC trains on (0: every kept transition).")
        ] = 5,
        demo_segment_len: Annotated[int, typer.Option("--demo-segment-len", min=1, help="Steps per demo window.")] = 60,
        query: Annotated[str, typer.Option("--query", help="Pair choice: disagreement | uniform.")] = "disagreement",
        segments_per_round: Annotated[
            int, typer.Option("--segments-per-round", min=0, help="Segments rolled out per round (0: automatic).")
        ] = 0,
        eval_episodes: Annotated[int, typer.Option("--eval-episodes", min=1, help="True-env episodes per evaluation.")] = 10,
        ensemble: Annotated[int, typer.Option("--ensemble", min=1, help="Reward ensemble members.")] = 3,
        reward_epochs: Annotated[int, typer.Option("--reward-epochs", min=1, help="Reward fit epochs per round.")] = 40,
        bc_updates: Annotated[int, typer.Option("--bc-updates", min=1, help="BC gradient steps.")] = 1000,
        bc_coef: Annotated[float, typer.Option("--bc-coef", min=0.0, help="BC term weight during PPO (0: off).")] = 1.0,
        value_warmup: Annotated[
            int, typer.Option("--value-warmup", min=0, help="Critic-only PPO steps before the first policy update.")
        ] = 20_000,
        n_envs: Annotated[
            int, typer.Option("--n-envs", min=1, help="Parallel envs (one process); 2048 steps per PPO update in all.")
        ] = 8,
        ppo_n_steps: Annotated[
            int, typer.Option("--ppo-n-steps", min=0, help="Steps per env per PPO update (0: 2048 / --n-envs).")
        ] = 0,
        ppo_lr: Annotated[
            float,
            typer.Option(
                "--ppo-lr",
                min=0.0,
                help="PPO learning rate (1e-4: SB3's 3e-4 made updates reach KL 0.5-13 and lose the policy; docs/results.md).",
            ),
        ] = PRODUCT_PPO_LR,
        ppo_epochs: Annotated[
            int, typer.Option("--ppo-epochs", min=1, help="Passes over each PPO rollout (fewer: smaller steps per update).")
        ] = 10,
        ppo_batch_size: Annotated[int, typer.Option("--ppo-batch-size", min=2, help="PPO minibatch size.")] = 64,
        target_kl: Annotated[
            Optional[float],
            typer.Option(
                "--target-kl",
                min=0.0,
                help="Stop a PPO update's epochs once its KL passes 1.5x this (0: no limit; default 0, 0.03 on Humanoid-v5).",
            ),
        ] = None,
        bc_floor: Annotated[
            Optional[float],
            typer.Option(
                "--bc-floor",
                min=0.0,
                max=1.0,
                help="The BC term's weight never decays below this share of --bc-coef (default 0, 1 on Humanoid-v5).",
            ),
        ] = None,
        fallen_reward: Annotated[
            Optional[str],
            typer.Option(
                "--fallen-reward",
                metavar="NUMBER|learned",
                help="PPO's reward, in the learned reward's normalised units, on steps after the env would have ended the episode; 'learned': the learned reward as it is (default -3 on Hopper-v5, else 'learned').",
            ),
        ] = None,
        first_round_labels: Annotated[
            Optional[float],
            typer.Option(
                "--first-round-labels",
                min=0.0,
                max=0.9,
                help="Share of --labels asked for in round 1, on the cloned policy's segments, before PPO first moves it; the later rounds split the rest (0: an even split; default: on Hopper-v5 what gives round 1 at least 25 labels, e.g. 0.25 of 100, else 0).",
            ),
        ] = None,
        lr_anneal: Annotated[
            Optional[bool],
            typer.Option(
                "--lr-anneal/--no-lr-anneal",
                help="PPO's learning rate falls linearly to 0 over --steps (default: on for Hopper-v5, off elsewhere).",
            ),
        ] = None,
        skip_fallen: Annotated[
            bool,
            typer.Option(
                "--skip-fallen/--keep-fallen",
                help="No segment to label starts after the policy has fallen (the one the fall is in is kept).",
            ),
        ] = True,
        bc_std_scaled: Annotated[
            bool,
            typer.Option(
                "--bc-std-scaled/--bc-std-absolute",
                help="After BC the policy samples with std 0.37 x each action's half range (absolute: 0.37).",
            ),
        ] = True,
    ) -> None:
        """Train from demos + synthetic preferences in-process; write metrics per round."""
        import gymnasium as gym

        if env not in gym.registry:
            raise typer.BadParameter(f"unknown gymnasium env id {env!r}; use e.g. Hopper-v5", param_hint="--env")
        if demos is not None and not demos.is_file():
            raise typer.BadParameter(f"demo file {demos} does not exist", param_hint="--demos")
        from trainer.run import RunConfig, run as run_loop
        from trainer.teachers import make_teacher
        from trainer.types import DemoFormatError

        params = parse_key_values(teacher_param, "--teacher-param", example="eps_mistake=0.2", value=number, empty_key=True)
        try:
            make_teacher(teacher, **params)
            config = RunConfig(
                env_id=env,
                demos=str(demos.resolve()) if demos else None,
                teacher=teacher,
                teacher_params=params,
                labels=labels,
                steps=steps,
                rounds=rounds,
                seed=seed,
                method=method,
                demo_episodes=demo_episodes,
                n_demo_segments=n_demo_segments,
                demo_segment_len=demo_segment_len,
                segments_per_round=segments_per_round,
                query_strategy=query,
                eval_episodes=eval_episodes,
                ensemble_size=ensemble,
                reward_epochs=reward_epochs,
                bc_updates=bc_updates,
                bc_coef=bc_coef,
                value_warmup_timesteps=value_warmup,
                n_envs=n_envs,
                ppo_n_steps=ppo_n_steps,
                ppo_lr=ppo_lr,
                ppo_n_epochs=ppo_epochs,
                ppo_batch_size=ppo_batch_size,
                ppo_target_kl=product_setting(env, "ppo_target_kl", target_kl),
                ppo_lr_anneal=lr_anneal_setting(env, lr_anneal),
                bc_floor=product_setting(env, "bc_floor", bc_floor),
                fallen_learned_reward=fallen_reward_setting(env, _fallen_reward(fallen_reward)),
                skip_fallen_windows=skip_fallen,
                bc_std_scaled=bc_std_scaled,
                first_round_labels=first_round_share_setting(env, first_round_labels, labels, rounds),
            )
            config.check()
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        try:
            metrics = run_loop(config, out, log=lambda line: typer.echo(line))
        except (DemoFormatError, FileNotFoundError, RuntimeError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(code=1) from None
        except OSError as exc:
            from preflab.commands._common import exit_if_disk_full

            exit_if_disk_full(exc, out, "run the same command again: it resumes after the last complete round")
            raise
        typer.echo(f"metrics: {metrics}")
