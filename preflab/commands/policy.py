"""``preflab policy export`` / ``preflab policy eval``: get a trained policy out of the worker.

The worker keeps every round's policy under ``<data>/experiments/<id>/checkpoints`` and,
when the experiment finishes, records in ``best_policy.json`` which one the learned
reward prefers (``trainer.loop.pick.select_by_learned_reward``). The last round is not always
the one to ship: PPO on a learned reward can walk off after reaching expert level.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import uuid
from pathlib import Path
from typing import Any

import typer

from preflab.commands._common import database, fail

policy_app = typer.Typer(help="Trained policies: export one round's policy, evaluate an export.", no_args_is_help=True)

POLICY_FILES = ("policy.zip", "vecnormalize.pkl", "ppo_config.json")
REQUIRED = ("policy.zip", "vecnormalize.pkl")
EXPORT_FILE = "policy.json"


def register(app: typer.Typer) -> None:
    app.add_typer(policy_app, name="policy")


def trained_rounds(root: Path) -> list[int]:
    """Rounds whose policy directory is complete (the worker renames it into place whole)."""
    rounds = []
    for d in (root / "checkpoints").glob("round_*"):
        suffix = d.name.removeprefix("round_")
        if suffix.isdigit() and all((d / f).is_file() for f in REQUIRED):
            rounds.append(int(suffix))
    return sorted(rounds)


def _read_pick(root: Path) -> dict[str, Any] | None:
    from app.contract.layout import BEST_POLICY_FILE

    path = root / BEST_POLICY_FILE
    try:
        pick = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        typer.echo(f"{path} is unreadable ({exc}); the worker rewrites it after its next reward fit.", err=True)
        return None
    return pick if isinstance(pick, dict) and isinstance(pick.get("round"), int) else None


def _env_steps(session: Any, experiment_id: int, r: int) -> int | None:
    from sqlalchemy import select

    from app.models import Metric

    value = session.scalar(
        select(Metric.value)
        .where(Metric.experiment_id == experiment_id, Metric.round_index == r, Metric.name == "env_steps")
        .order_by(Metric.id.desc())
        .limit(1)
    )
    return None if value is None else int(value)


@policy_app.command("export")
def export(
    experiment: str = typer.Option(..., "--experiment", "-e", help="Experiment name or id."),
    out: Path = typer.Option(..., "--out", "-o", help="New (or empty) directory to write the policy to."),
    round_: int = typer.Option(None, "--round", min=0, help="This round's policy (0 is the BC clone)."),
    best: bool = typer.Option(False, "--best", help="The round the learned reward prefers (the default)."),
    last: bool = typer.Option(False, "--last", help="The newest trained round."),
) -> None:
    """Copy one round's policy to OUT, with a policy.json saying where it came from.

    OUT gets policy.zip, vecnormalize.pkl and ppo_config.json (load them with
    trainer.ppo.load_bundle) and policy.json (experiment, env, round, how it was chosen,
    env steps)."""
    from app.contract.layout import PICK_METHOD, experiment_dir, round_policy_dir
    from preflab.commands.worker import find_experiment

    if (round_ is not None) + best + last > 1:
        fail("Give at most one of --round N, --best, --last.", code=2)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        fail(f"{out} exists and is not an empty directory; give a new directory to --out (nothing was written).")
    with database() as db, db.read_session() as s:
        exp = find_experiment(s, experiment)
        name, exp_id, env_id = exp.name, exp.id, exp.env_id
        root = experiment_dir(db.settings.data_dir, exp_id)
        rounds = trained_rounds(root)
        if not rounds:
            fail(
                f"Experiment {name!r} has no trained policy yet (looked in {root / 'checkpoints'}); "
                f"start its trainer: preflab worker --experiment {name}"
            )
        pick = None
        if round_ is not None:
            if round_ not in rounds:
                fail(
                    f"Round {round_} of {name!r} has no policy yet; trained rounds: "
                    f"{_span(rounds)}. Give one of those to --round, or --best / --last."
                )
            chosen, how = round_, f"round {round_}, asked for with --round"
        elif last:
            chosen, how = rounds[-1], "the last trained round (--last)"
        else:
            pick = _read_pick(root)
            if pick is None:
                chosen, how = rounds[-1], "the last trained round (no learned-reward pick yet)"
                typer.echo(
                    f"No learned-reward pick yet for {name!r} (the worker makes it when the experiment "
                    f"finishes); exporting the last trained round, {chosen}.",
                    err=True,
                )
            elif pick["round"] not in rounds:
                fail(
                    f"best_policy.json under {root} names round {pick['round']}, which has no policy "
                    f"directory; export --last or --round N (trained rounds: {_span(rounds)})."
                )
            else:
                chosen = int(pick["round"])
                how = f"{pick.get('method') or PICK_METHOD} (reward model of round {pick.get('reward_model_round')})"
        env_steps = _env_steps(s, exp_id, chosen)
    source = round_policy_dir(root, chosen)
    info = {
        "experiment": name,
        "experiment_id": exp_id,
        "env_id": env_id,
        "round": chosen,
        "chosen_by": how,
        "env_steps": 0 if chosen == 0 and env_steps is None else env_steps,
        "scores": pick.get("scores") if pick else None,
        "reward_model_round": pick.get("reward_model_round") if pick else None,
        "source": str(source),
        "exported_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    _write_export(source, out, info)
    typer.echo(f"exported round {chosen} of {name!r} ({how}) to {out}")
    typer.echo(f"evaluate it: preflab policy eval --dir {out}")


def _span(rounds: list[int]) -> str:
    return (
        f"{rounds[0]}..{rounds[-1]}"
        if rounds == list(range(rounds[0], rounds[-1] + 1))
        else ", ".join(map(str, rounds))
    )


def _write_export(source: Path, out: Path, info: dict[str, Any]) -> None:
    """Build the export under a temporary sibling name, then rename it into place, so an
    interrupted export (a full disk) leaves no half-copied policy at ``out``."""
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:6]}")
    try:
        tmp.mkdir()
        for f in POLICY_FILES:
            if (source / f).is_file():
                shutil.copy2(source / f, tmp / f)
        (tmp / EXPORT_FILE).write_text(json.dumps(info, indent=2) + "\n")
        if out.exists():
            out.rmdir()  # checked empty above
        tmp.rename(out)
    except OSError as exc:
        from preflab.commands._common import exit_if_disk_full

        exit_if_disk_full(exc, out.parent, "export again")
        raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@policy_app.command("eval")
def eval_(
    directory: Path = typer.Option(..., "--dir", "-d", help="A directory written by `preflab policy export`."),
    episodes: int = typer.Option(10, "--episodes", "-n", min=1, help="True-env episodes to average."),
    env: str = typer.Option(None, "--env", help="Gymnasium env id (default: the one in policy.json)."),
    seed: int = typer.Option(0, "--seed", help="Episode k is reset with seed + k."),
) -> None:
    """Print an exported policy's true return, mean ± std over EPISODES episodes.

    Deterministic actions on the env's own reward and termination (what the dashboard's
    true-return plot shows per round)."""
    missing = [f for f in REQUIRED if not (directory / f).is_file()]
    if missing:
        fail(
            f"{directory} is not an exported policy ({', '.join(missing)} missing); "
            f"make one with: preflab policy export --experiment NAME --out {directory}"
        )
    info: dict[str, Any] = {}
    if (directory / EXPORT_FILE).is_file():
        try:
            info = json.loads((directory / EXPORT_FILE).read_text())
        except ValueError as exc:
            fail(f"{directory / EXPORT_FILE} is not valid JSON ({exc}); pass --env ENV_ID to evaluate anyway.")
    env_id = env or info.get("env_id")
    if not env_id:
        fail(f"{directory} has no {EXPORT_FILE} naming its env; pass --env, e.g. --env Hopper-v5.")

    import pickle
    import zipfile

    import gymnasium

    from trainer.loop.evaluation import evaluate_bundle
    from trainer.ppo import load_bundle

    try:
        bundle = load_bundle(directory, env_id, seed=seed)
    except (
        gymnasium.error.Error,
        ValueError,
        OSError,
        EOFError,
        KeyError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
    ) as exc:
        fail(f"Could not load the policy in {directory} for {env_id}: {exc}")
    try:
        mean, std = evaluate_bundle(bundle, env_id, episodes, seed=seed)
    finally:
        bundle.close()
    where = f" (round {info['round']} of {info['experiment']!r})" if "round" in info and "experiment" in info else ""
    typer.echo(f"true return over {episodes} episodes of {env_id}{where}: {mean:.1f} ± {std:.1f}")
