"""Off-policy experts (SAC, TD3): training, checkpoints with the replay buffer, stopping on
SIGTERM, resuming with the same step accounting, periodic evaluation, best-model
selection, loading; on real MuJoCo (Hopper-v5) at a tiny budget."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_pkl
from typer.testing import CliRunner

from preflab.cli import app
from trainer.demos import collect_demos
from trainer.experts import (
    IdentityObsNormalizer,
    bundled_expert_dir,
    evaluate_expert,
    latest_checkpoint,
    load_expert,
    train_expert,
)

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
ENV = "Hopper-v5"
LEARNING_STARTS = 100
# Tiny nets and buffer: a few hundred steps take a second or two.
TINY_SAC = {"learning_starts": LEARNING_STARTS, "batch_size": 64, "buffer_size": 20_000, "policy_kwargs": {"net_arch": [32, 32]}}
TINY_PARAMS = [f"{k}={json.dumps(v)}" for k, v in TINY_SAC.items()]


def flat(output: str) -> str:
    """CLI output without rich's box drawing and line wrapping, for substring checks."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", output)


def buffer_size(path: Path) -> int:
    return load_from_pkl(path).size()


def train_log(out: Path) -> list[dict[str, str]]:
    with (out / "train_log.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def saved_model(path: Path) -> SAC:
    return SAC.load(str(path), device="cpu", buffer_size=1)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 300-step SAC run: its dir holds out/ and ckpt/."""
    root = tmp_path_factory.mktemp("sac")
    train_expert(
        ENV, root / "out", 300, seed=0, algo="sac", checkpoint_dir=root / "ckpt", checkpoint_every=1000,
        hyperparams=TINY_SAC, eval_every=150, eval_every_episodes=1, eval_episodes=1, log=lambda s: None, command="t",
    )  # fmt: skip
    return root


def test_sac_stopped_by_sigterm_resumes_where_it_stopped(tmp_path: Path) -> None:
    out, ckpt = tmp_path / "out", tmp_path / "ckpt"
    args = ["expert", "train", "--env", ENV, "--algo", "sac", "--out", str(out), "--checkpoints", str(ckpt),
            "--steps", "100000", "--checkpoint-every", "100000", "--eval-every", "200", "--eval-every-episodes", "1",
            "--eval-episodes", "1", "--log-every", "100"]  # fmt: skip
    for p in TINY_PARAMS:
        args += ["--param", p]
    code = "import sys; from preflab.cli import app; sys.argv[0] = 'preflab'; app()"
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # wait until it is past learning_starts and has trained a while
        lines.append(line)
        m = re.match(r"\s*([\d,]+)/100,000 steps", line)
        if m and int(m.group(1).replace(",", "")) >= 300:
            break
    proc.send_signal(signal.SIGTERM)
    output = "".join(lines) + proc.stdout.read()
    assert proc.wait(timeout=60) == 130, output
    assert "training SAC on Hopper-v5" in output and "checkpoint saved, continue with --resume" in output, output

    found = latest_checkpoint(ckpt)
    assert found is not None and found.timesteps >= 300, output
    stopped = found.timesteps
    assert found.state["algo"] == "sac" and found.state["timesteps"] == stopped
    assert json.loads((ckpt / "train_state.json").read_text())["algo"] == "sac"
    # The stop came at a step boundary: every counted step is in the buffer and trained on.
    assert found.replay_buffer is not None and buffer_size(found.replay_buffer) == stopped
    assert saved_model(found.model)._n_updates == stopped - LEARNING_STARTS
    # A kill during the next checkpoint's write would leave these behind; they must not count.
    (ckpt / f"tmp_expert_{stopped + 50}_steps.zip").write_bytes(b"half a zip")
    (ckpt / f"expert_replay_buffer_{stopped + 50}_steps.pkl").write_bytes(b"not a buffer")
    (ckpt / f"expert_state_{stopped + 50}_steps.json").write_text("{}")
    assert latest_checkpoint(ckpt).timesteps == stopped

    res = runner.invoke(app, ["expert", "train", "--env", ENV, "--out", str(out), "--checkpoints", str(ckpt), "--resume",
                              "--steps", str(stopped + 200), "--eval-every", "200", "--eval-every-episodes", "1",
                              "--eval-episodes", "2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert f"resuming Hopper-v5 from expert_{stopped}_steps.zip (SAC, {stopped} steps" in res.output
    assert f"replay buffer of {stopped:,d} transitions" in res.output

    final = latest_checkpoint(ckpt)
    assert final.timesteps == stopped + 200  # num_timesteps continued
    assert buffer_size(final.replay_buffer) == stopped + 200  # the buffer continued, not refilled
    # learning_starts was not applied again: one update per step after the first 100 in all.
    assert saved_model(final.model)._n_updates == stopped + 200 - LEARNING_STARTS
    assert sorted(p.name for p in ckpt.glob("*replay_buffer*")) == [f"expert_replay_buffer_{stopped + 200}_steps.pkl"]
    assert not list(ckpt.glob("tmp_*")) and not (ckpt / f"expert_state_{stopped + 50}_steps.json").exists()
    assert len(final.state["commands"]) == 2

    meta = json.loads((out / "expert.json").read_text())
    assert meta["algo"] == "sac" and meta["normalize_obs"] is False and meta["trained_timesteps"] == stopped + 200
    assert meta["hyperparams"]["learning_starts"] == LEARNING_STARTS and meta["hyperparams"]["tau"] == 0.005
    assert not (out / "vecnormalize.pkl").exists()
    # train_log.csv: one row per evaluation across both invocations, steps increasing.
    rows = train_log(out)
    steps = [int(r["steps"]) for r in rows]
    assert steps == sorted(set(steps)) and steps[0] == 200 and steps[-1] == stopped + 200
    assert all(np.isfinite(float(r["eval_return_mean"])) and float(r["wall_s"]) > 0 for r in rows)
    # The expert is the best-evaluated model.
    best = max(float(r["eval_return_mean"]) for r in rows)
    assert meta["selection"]["rule"] == "best"
    assert float(next(r for r in rows if int(r["steps"]) == meta["timesteps"])["eval_return_mean"]) == best

    model, normalizer = load_expert(out)
    assert isinstance(model, SAC) and isinstance(normalizer, IdentityObsNormalizer)
    demos = collect_demos(out, n_episodes=2, seed=3, command="t")
    assert demos.n_episodes == 2 and demos.meta["expert_algo"] == "sac" and demos.obs.shape[1] == 11
    # The saved expert plays exactly as it did in the evaluation recorded in expert.json.
    returns, _ = evaluate_expert(out, n_episodes=2, seed=meta["eval"]["seed"])
    assert np.mean(returns) == pytest.approx(meta["eval"]["mean_return"], rel=1e-5)


def test_resume_without_a_saved_buffer_refills_it_before_updating(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    common = dict(checkpoint_dir=ckpt, eval_every=0, eval_episodes=1, log=lambda s: None)
    train_expert(ENV, tmp_path / "a", 300, algo="sac", hyperparams=TINY_SAC, replay_buffer_checkpoints=False, **common)
    found = latest_checkpoint(ckpt)
    assert found.timesteps == 300 and found.replay_buffer is None and not list(ckpt.glob("*replay_buffer*"))
    logs: list[str] = []
    result = train_expert(ENV, tmp_path / "b", 500, resume=True, **dict(common, log=logs.append))
    assert result.trained_timesteps == 500 and result.algo == "sac"
    assert any("no replay buffer: collecting 100 steps" in line for line in logs), logs
    final = latest_checkpoint(ckpt)
    assert buffer_size(final.replay_buffer) == 200  # started empty at 300
    # 200 updates before the stop; after it, none until the buffer held 100 transitions again.
    assert saved_model(final.model)._n_updates == (300 - LEARNING_STARTS) + (200 - 100)
    assert saved_model(final.model).gradient_steps == 1


def test_td3_expert_trains_and_loads(tmp_path: Path) -> None:
    td3 = {"learning_starts": 50, "batch_size": 32, "buffer_size": 5000, "policy_kwargs": {"net_arch": [32, 32]}}
    result = train_expert(ENV, tmp_path / "out", 200, algo="td3", checkpoint_dir=tmp_path / "ckpt", hyperparams=td3,
                          eval_every=100, eval_every_episodes=1, eval_episodes=1, final_model="last",
                          log=lambda s: None)  # fmt: skip
    assert result.algo == "td3" and result.timesteps == result.trained_timesteps == 200
    meta = json.loads((tmp_path / "out" / "expert.json").read_text())
    assert meta["algo"] == "td3" and meta["selection"]["rule"] == "last"
    assert meta["hyperparams"]["action_noise_std"] == 0.1 and meta["hyperparams"]["policy_delay"] == 2
    model, normalizer = load_expert(tmp_path / "out")
    assert type(model).__name__ == "TD3" and isinstance(normalizer, IdentityObsNormalizer)
    assert len(collect_demos(tmp_path / "out", n_episodes=1, command="t").obs) > 0


def test_default_algorithm_and_settings_per_env() -> None:
    from trainer.experts import default_algo, default_hyperparams

    assert default_algo("Hopper-v5") == "ppo" and default_algo("Humanoid-v5") == "sac"
    sac = default_hyperparams("Humanoid-v5")
    assert sac == sac | {"learning_starts": 10_000, "batch_size": 256, "buffer_size": 1_000_000, "learning_rate": 3e-4,
                         "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1}  # fmt: skip
    assert sac["policy_kwargs"] == {"net_arch": [256, 256]}
    td3 = default_hyperparams("Humanoid-v5", "td3")
    assert td3["learning_rate"] == 1e-3 and td3["policy_kwargs"] == {"net_arch": [400, 300]}
    assert default_hyperparams("Hopper-v5")["n_steps"] == 2048  # PPO, as before


def test_an_expert_json_without_algo_loads_as_ppo(tmp_path: Path) -> None:
    """The bundled Hopper expert's format (PPO + vecnormalize.pkl) keeps working without the new fields."""
    src = bundled_expert_dir(ENV)
    dst = tmp_path / "hopper"
    shutil.copytree(src, dst)
    meta = json.loads((dst / "expert.json").read_text())
    for key in ("algo", "normalize_obs"):
        meta.pop(key, None)
    (dst / "expert.json").write_text(json.dumps(meta))
    model, vecnorm = load_expert(dst)
    assert type(model).__name__ == "PPO" and vecnorm.training is False and not np.allclose(vecnorm.obs_rms.mean, 0)
    returns, _ = evaluate_expert(dst, n_episodes=1)
    assert returns[0] > 2000
    (dst / "vecnormalize.pkl").unlink()
    res = runner.invoke(app, ["expert", "eval", "--expert", str(dst)])
    assert res.exit_code == 2 and "vecnormalize.pkl is missing" in flat(res.output)


def test_cli_names_bad_algorithms_and_settings(tmp_path: Path, sac_run: Path) -> None:
    base = ["expert", "train", "--env", ENV, "--out", str(tmp_path / "e")]
    res = runner.invoke(app, [*base, "--algo", "foo"])
    assert res.exit_code == 2 and "unknown algorithm 'foo'; use one of ppo, sac, td3" in flat(res.output)
    res = runner.invoke(app, [*base, "--algo", "sac", "--param", "learning_strats=10"])
    assert res.exit_code == 2 and "SAC has no setting 'learning_strats'" in flat(res.output)
    res = runner.invoke(app, [*base, "--param", "oops"])
    assert res.exit_code == 2 and "is not KEY=VALUE" in flat(res.output)
    res = runner.invoke(app, [*base, "--final-model", "worst"])
    assert res.exit_code == 2 and "use best or last" in flat(res.output)
    assert not (tmp_path / "e").exists()  # nothing was started

    resume = [*base, "--checkpoints", str(sac_run / "ckpt"), "--resume", "--steps", "400"]
    res = runner.invoke(app, [*resume, "--algo", "td3"])
    assert res.exit_code == 2 and "are a sac run, not td3; resume with --algo sac" in flat(res.output)
    res = runner.invoke(app, [*resume, "--param", "learning_starts=5"])
    assert res.exit_code == 2 and "keeps the settings it started with" in flat(res.output)
    res = runner.invoke(app, [*base, "--algo", "sac", "--checkpoints", str(sac_run / "ckpt")])
    assert res.exit_code == 2 and "already holds checkpoints; add --resume" in flat(res.output)
    assert latest_checkpoint(sac_run / "ckpt").timesteps == 300  # the refused commands touched nothing


def test_signals_are_handled_only_while_training(sac_run: Path) -> None:
    """SIGINT/SIGTERM handlers are put back once training returns."""
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    meta = json.loads((sac_run / "out" / "expert.json").read_text())
    assert meta["algo"] == "sac" and meta["timesteps"] in (150, 300)
    assert [int(r["steps"]) for r in train_log(sac_run / "out")] == [150, 300]
