"""A round's PPO (``trainer.loop.ppo_round``): the run's PPO settings reach PPO and
survive a resume, impossible ones are refused, the learning rate anneals over the whole
run, the training horizon, and the true-reward baseline's BC term."""

import json

import pytest

from app.contract.settings import LearningSettings as RunConfig
from tests.trainer.loop.support import _config, _rows, stop_in_round_2
from trainer.run import run


def test_annealed_learning_rate_falls_with_the_run_steps_across_rounds():
    from trainer.loop.ppo_round import anneal_learning_rate
    from trainer.ppo import PPOConfig, finetune, new_bundle

    bundle = new_bundle("Hopper-v5", seed=0, config=PPOConfig(n_envs=2, n_steps=256))
    lrs = []
    for _ in range(2):  # two rounds, one learn() call each, as the run does
        anneal_learning_rate(bundle.model, 3e-4, total_steps=2048)
        bundle = finetune(bundle, None, "Hopper-v5", 1024, value_warmup_timesteps=0)
        lrs.append(bundle.model.policy.optimizer.param_groups[0]["lr"])
    bundle.close()
    # Each round's last update (after its last rollout) used lr × (1 − steps so far / 2048),
    # the steps counted over both rounds: half way after round 1, zero at the end.
    assert lrs[0] == pytest.approx(3e-4 * (1 - 1024 / 2048), rel=0.01)
    assert lrs[1] == pytest.approx(0.0, abs=1e-9)


def test_ppo_epochs_and_minibatch_reach_ppo_and_survive_a_resume(demos_file, tmp_path):
    import json

    from trainer.ppo import load_bundle

    out = tmp_path / "epochs"
    settings = dict(ppo_n_epochs=2, ppo_batch_size=128)
    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file, **settings), out, log=stop_in_round_2)
    saved = json.loads((out / "config.json").read_text())
    assert saved["ppo_n_epochs"] == 2 and saved["ppo_batch_size"] == 128
    bundle = load_bundle(out / "checkpoints" / "round_001", "Hopper-v5", seed=0)
    assert bundle.model.n_epochs == 2 and bundle.model.batch_size == 128
    bundle.close()
    # The same directory with other PPO settings is refused, naming the one that differs.
    with pytest.raises(RuntimeError, match="ppo_n_epochs"):
        run(_config(demos_file, ppo_n_epochs=3, ppo_batch_size=128), out)
    run(_config(demos_file, **settings), out)
    assert [r["round"] for r in _rows(out / "metrics.csv")] == ["0", "1", "2"]


def test_a_longer_training_horizon_reaches_ppo_and_the_segments_to_label(demos_file, tmp_path):
    """At 400 steps a gait that falls later is never seen in training; at 1,000 (the true
    env's limit) PPO's episodes and the clips to label run that long."""
    from trainer.ppo import load_bundle
    from trainer.types import Segment

    out = tmp_path / "long"
    run(_config(demos_file, rounds=1, labels=8, training_horizon=1000), out)
    assert json.loads((out / "config.json").read_text())["training_horizon"] == 1000
    starts = [Segment.load(p).meta["start_step"] for p in (out / "segments").rglob("*.npz")]
    assert starts and max(starts) >= 400  # no clip could start there on the 400-step default
    bundle = load_bundle(out / "checkpoints" / "round_001", "Hopper-v5", seed=0)
    assert bundle.config.horizon == 1000
    assert bundle.vecnorm.venv.envs[0].spec.max_episode_steps == 1000
    bundle.close()
    with pytest.raises(ValueError, match="training_horizon"):
        RunConfig(training_horizon=-1)


def test_impossible_ppo_settings_are_refused_before_anything_runs():
    with pytest.raises(ValueError, match="ppo_n_epochs"):
        RunConfig(ppo_n_epochs=0)
    with pytest.raises(ValueError, match="ppo_batch_size"):
        RunConfig(ppo_batch_size=1)


def test_the_true_reward_baseline_keeps_the_bc_term_only_when_asked(demos_file, tmp_path):
    """``true_reward_bc_term``: PPO on the true reward with the BC term bc_pref uses (the
    fair ceiling of a BC-regularised method); without it, the plain PPO baseline."""
    for keep, name in ((True, "with"), (False, "without")):
        out = tmp_path / name
        run(_config(demos_file, method="true_reward", rounds=1, true_reward_bc_term=keep, bc_floor=1.0), out)
        stats = _rows(out / "ppo_stats.csv")
        assert len(stats) == 1
        if keep:
            assert float(stats[0]["bc_weight"]) == 1.0 and float(stats[0]["bc_loss"]) >= 0
        else:
            assert stats[0]["bc_weight"] == ""
