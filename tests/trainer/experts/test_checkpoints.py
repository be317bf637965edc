"""An expert run's checkpoints (``trainer.experts.checkpoints``): written on schedule and
on SIGTERM, found (incomplete ones skipped), pruned, and resumed from with the run's own
settings and step accounting; for SAC with the replay buffer, or refilling it."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import SAC
from typer.testing import CliRunner

from preflab.cli import app
from tests.trainer.experts.support import (
    ENV,
    LEARNING_STARTS,
    TINY_PARAMS,
    TINY_PPO,
    TINY_SAC,
    buffer_size,
    saved_model,
    train,
    train_log,
)
from trainer.demos import collect_demos
from trainer.experts import (
    IdentityObsNormalizer,
    evaluate_expert,
    latest_checkpoint,
    load_expert,
)

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[3]


def test_training_resumes_from_the_latest_checkpoint(tmp_path: Path) -> None:
    ckpt = tmp_path / "ckpt"
    train("Hopper-v5", tmp_path / "a", 512, seed=1, checkpoint_dir=ckpt, checkpoint_every=256,
          hyperparams=TINY_PPO, eval_episodes=1, log=lambda s: None)  # fmt: skip
    assert latest_checkpoint(ckpt)[2] == 512
    state = json.loads((ckpt / "train_state.json").read_text())
    assert state["hyperparams"]["n_steps"] == 256 and state["wall_time_s"] > 0

    logs: list[str] = []
    result = train("Hopper-v5", tmp_path / "b", 1024, seed=99, checkpoint_dir=ckpt, checkpoint_every=256,
                   resume=True, eval_episodes=1, log=logs.append)  # fmt: skip
    assert result.timesteps == 1024  # continued to the total, did not start again from 0
    assert any("resuming Hopper-v5 from expert_512_steps.zip" in line for line in logs)
    meta = json.loads((tmp_path / "b" / "expert.json").read_text())
    assert meta["seed"] == 1 and meta["hyperparams"]["n_steps"] == 256  # the run's own settings
    assert meta["wall_time_s"] >= state["wall_time_s"]
    # Old checkpoints are pruned to the newest few.
    assert len(list(ckpt.glob("expert_*_steps.zip"))) == 3

    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train("Hopper-v5", tmp_path / "c", 512, checkpoint_dir=tmp_path / "empty", resume=True, log=lambda s: None)
    with pytest.raises(ValueError, match="for 'Hopper-v5', not 'Walker2d-v5'"):
        train("Walker2d-v5", tmp_path / "d", 2048, checkpoint_dir=ckpt, resume=True, log=lambda s: None)


def test_sigterm_leaves_a_checkpoint_to_resume_from(tmp_path: Path) -> None:
    """A killed training run (``kill``, a container stop) must not lose its progress."""
    ckpt = tmp_path / "ckpt"
    code = (
        "from trainer.experts import ExpertConfig, train_expert\n"
        f"config = ExpertConfig(env_id='Hopper-v5', out_dir={str(tmp_path / 'out')!r}, total_timesteps=10_000_000, seed=0,"
        f" checkpoint_dir={str(ckpt)!r}, checkpoint_every=10_000_000, hyperparams={TINY_PPO!r})\n"
        "train_expert(config, log=lambda s: print(s, flush=True))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT)  # fmt: skip
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert "training PPO on Hopper-v5" in first, first
    time.sleep(2.0)  # let it take some steps
    proc.send_signal(signal.SIGTERM)
    out = first + proc.stdout.read()
    assert proc.wait(timeout=60) != 0
    assert "checkpoint saved, continue with --resume" in out, out
    found = latest_checkpoint(ckpt)
    assert found is not None and found[2] > 0
    assert json.loads((ckpt / "train_state.json").read_text())["timesteps"] == found[2]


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
    train(ENV, tmp_path / "a", 300, algo="sac", hyperparams=TINY_SAC, replay_buffer_checkpoints=False, **common)
    found = latest_checkpoint(ckpt)
    assert found.timesteps == 300 and found.replay_buffer is None and not list(ckpt.glob("*replay_buffer*"))
    logs: list[str] = []
    result = train(ENV, tmp_path / "b", 500, resume=True, **dict(common, log=logs.append))
    assert result.trained_timesteps == 500 and result.algo == "sac"
    assert any("no replay buffer: collecting 100 steps" in line for line in logs), logs
    final = latest_checkpoint(ckpt)
    assert buffer_size(final.replay_buffer) == 200  # started empty at 300
    # 200 updates before the stop; after it, none until the buffer held 100 transitions again.
    assert saved_model(final.model)._n_updates == (300 - LEARNING_STARTS) + (200 - 100)
    assert saved_model(final.model).gradient_steps == 1
