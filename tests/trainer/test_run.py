import csv
import json
import re

import pytest
from typer.testing import CliRunner

from preflab.cli import app
from app.contract.budget import labels_schedule
from app.contract.settings import LearningSettings as RunConfig
from trainer.run import METRIC_FIELDS, run

TINY = [
    "--labels", "16", "--steps", "2048", "--rounds", "2", "--set", "n_envs=2", "--set", "ppo_n_steps=256",
    "--set", "value_warmup_timesteps=512", "--set", "reward_epochs=5", "--set", "bc_updates=50",
    "--set", "eval_episodes=2", "--set", "segments_per_round=12", "--set", "n_demo_segments=5",
]


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_preflab_run_writes_metrics_per_round(demos_file, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--out", str(out), "--demos", str(demos_file), *TINY])
    assert result.exit_code == 0, result.output
    rows = _rows(out / "metrics.csv")
    assert list(rows[0]) == METRIC_FIELDS
    assert [r["round"] for r in rows] == ["0", "1", "2"]
    assert [int(r["labels"]) for r in rows] == [0, 8, 16]
    assert int(rows[1]["env_steps"]) > 0 and int(rows[2]["env_steps"]) > int(rows[1]["env_steps"])
    assert all(r["true_return_mean"] for r in rows)
    assert rows[2]["return_corr"] and rows[2]["train_loss"]
    labels = _rows(out / "labels.csv")
    assert len(labels) == 16 and {r["choice"] for r in labels} <= {"left", "right", "equal"}
    assert all((out / "segments" / r["left"]).exists() for r in labels)
    for r in (1, 2):
        ckpt = out / "checkpoints" / f"round_{r:03d}"
        assert (ckpt / "policy.zip").exists() and (ckpt / "reward_model" / "reward_model.pt").exists()
    assert (out / "checkpoints" / "round_000" / "bc_loss.csv").exists()
    # A second start with the same settings finds the run complete and adds nothing.
    again = CliRunner().invoke(app, ["run", "--out", str(out), "--demos", str(demos_file), *TINY])
    assert again.exit_code == 0, again.output
    assert len(_rows(out / "metrics.csv")) == 3


def _config(demos_file, **kw):
    base = dict(
        env_id="Hopper-v5", demos=str(demos_file), labels=16, steps=2048, rounds=2, n_envs=2, ppo_n_steps=256,
        value_warmup_timesteps=512, reward_epochs=5, bc_updates=50, eval_episodes=2, segments_per_round=12,
    )
    base.update(kw)
    return RunConfig(**base)


def stop_in_round_2(line: str) -> None:
    """A run's log callback that interrupts it as round 2 starts (round 1 is complete)."""
    if line.startswith("round 2:"):
        raise KeyboardInterrupt


def test_an_interrupted_run_resumes_from_its_last_round(demos_file, tmp_path):
    out = tmp_path / "run"

    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file), out, log=stop_in_round_2)
    assert [r["round"] for r in _rows(out / "metrics.csv")] == ["0", "1"]
    lines = []
    run(_config(demos_file), out, log=lines.append)
    assert lines[0] == f"resuming {out} after round 1"
    rows = _rows(out / "metrics.csv")
    assert [r["round"] for r in rows] == ["0", "1", "2"]
    assert len(_rows(out / "labels.csv")) == 16
    assert float(rows[2]["wall_time_s"]) > float(rows[1]["wall_time_s"])
    # Other settings in the same directory are refused, naming what differs.
    with pytest.raises(RuntimeError, match="labels"):
        run(_config(demos_file, labels=32), out)


def test_bc_only_evaluates_the_cloned_policy_once(demos_file, tmp_path):
    run(_config(demos_file, method="bc_only"), tmp_path / "bc")
    rows = _rows(tmp_path / "bc" / "metrics.csv")
    assert len(rows) == 1 and rows[0]["method"] == "bc_only" and rows[0]["env_steps"] == "0"


def test_bad_settings_are_explained(demos_file, tmp_path):
    runner = CliRunner(env={"COLUMNS": "400"})  # no line wrapping inside the error box
    bad_teacher = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(demos_file), "--teacher", "guru"])
    assert bad_teacher.exit_code != 0 and "oracle" in bad_teacher.output
    bad_method = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(demos_file), "--method", "magic"])
    assert bad_method.exit_code != 0 and "bc_pref" in bad_method.output
    no_file = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), "--demos", str(tmp_path / "none.npz")])
    assert no_file.exit_code != 0 and "does not exist" in no_file.output


def test_labels_are_spread_over_rounds():
    assert labels_schedule(500, 10) == [50] * 10
    assert labels_schedule(11, 3) == [4, 4, 3]
    # A share asked for up front: round 1 gets it, the later rounds split the rest.
    assert labels_schedule(100, 10, 0.25) == [25] + [9, 9, 9] + [8] * 6
    assert labels_schedule(500, 10, 0.25) == [125] + [42] * 6 + [41] * 3
    # Never fewer in round 1 than an even split would give it.
    assert labels_schedule(100, 10, 0.01) == [10] * 10


class _TwoAtOnce:
    """Labels as two labellers answering at once give them: round 1 gets 3 more than it
    asked for (its quota was passed while the last answers were in flight)."""

    def __init__(self, config):
        from trainer.run import TeacherLabels

        self.inner = TeacherLabels(config)
        self.asked: list[int] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        self.asked.append(n)
        return self.inner.collect(r, segments, n + 3 if r == 1 else n, reward_model, rng)


def test_labels_beyond_a_rounds_quota_come_off_the_next_rounds_so_the_budget_holds(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file, labels=16, rounds=2)
    source = _TwoAtOnce(config)
    Run(config, tmp_path / "over", log=lambda _: None, labels=source).run()
    assert source.asked == [8, 5]
    assert len(_rows(tmp_path / "over" / "labels.csv")) == 16
    assert [r["labels"] for r in _rows(tmp_path / "over" / "metrics.csv")] == ["0", "11", "16"]


class _Slow:
    """Labels that arrive one by one, the round's model refitted live after each."""

    def __init__(self, config):
        from trainer.run import TeacherLabels

        self.inner = TeacherLabels(config)
        self.fits: list[tuple[int, float]] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        answers = self.inner.collect(r, segments, n, reward_model, rng)
        for k in range(1, len(answers)):
            fit = preview(answers[:k])
            self.fits.append((k, fit.train_loss))
        return answers


def test_live_fits_while_labels_arrive_leave_the_run_as_it_was(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file)
    Run(config, tmp_path / "plain", log=lambda _: None).run()
    slow = _Slow(config)
    Run(config, tmp_path / "live", log=lambda _: None, labels=slow).run()
    assert [k for k, _ in slow.fits] == list(range(1, 8)) * 2  # 8 labels a round: 7 live fits each
    assert len({loss for _, loss in slow.fits}) > 1  # each fit saw the labels it was given
    assert _rows(tmp_path / "live" / "metrics.csv") == [
        {**row, "wall_time_s": live["wall_time_s"]}
        for row, live in zip(_rows(tmp_path / "plain" / "metrics.csv"), _rows(tmp_path / "live" / "metrics.csv"))
    ]
    assert _rows(tmp_path / "live" / "labels.csv") == _rows(tmp_path / "plain" / "labels.csv")


def test_a_run_asks_for_the_first_rounds_share_of_labels_up_front(demos_file, tmp_path):
    out = tmp_path / "front"
    run(_config(demos_file, first_round_labels=0.75), out)
    per_round = [r["round"] for r in _rows(out / "labels.csv")]
    assert per_round.count("1") == 12 and per_round.count("2") == 4
    assert [r["labels"] for r in _rows(out / "metrics.csv")] == ["0", "12", "16"]
    # A share that leaves a later round without a label is refused before anything runs.
    with pytest.raises(ValueError, match="later rounds"):
        RunConfig(labels=10, rounds=10, first_round_labels=0.25)
    with pytest.raises(ValueError, match="first_round_labels"):
        RunConfig(first_round_labels=1.0)
    # `preflab run --set first_round_labels=…` saves the share; one that starves later
    # rounds is refused with exit 2 and writes nothing.
    told = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "cli"), "--method", "bc_only", "--set", "bc_updates=5",
                                    "--set", "eval_episodes=1", "--set", "first_round_labels=0.3"])  # fmt: skip
    assert told.exit_code == 0, told.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["first_round_labels"] == 0.3
    starved = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "starved"), "--labels", "10",
                                       "--set", "first_round_labels=0.3"])  # fmt: skip
    flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", starved.output).split())  # typer's error box, flattened
    assert starved.exit_code == 2 and "for the 9 later rounds" in flat and not (tmp_path / "starved").exists()


def test_demo_pairs_are_added_each_round_without_counting_as_labels(demos_file, tmp_path):
    out = tmp_path / "demo-pairs"

    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file, demo_prefs=4, n_demo_segments=3, demo_segment_len=40), out, log=stop_in_round_2)
    run(_config(demos_file, demo_prefs=4, n_demo_segments=3, demo_segment_len=40), out)
    auto = _rows(out / "auto_labels.csv")
    assert [r["round"] for r in auto] == ["1"] * 4 + ["2"] * 4
    assert {r["choice"] for r in auto} == {"left"} and {r["is_val"] for r in auto} == {"0"}
    # Left: a 40-step window of the demos BC trained on; right: as long a piece of a policy segment.
    from trainer.types import Segment

    for r in auto:
        left, right = Segment.load(out / "segments" / r["left"]), Segment.load(out / "segments" / r["right"])
        assert left.meta["source"] == "demo" and right.meta["source"] == "policy-window"
        assert left.n_steps == right.n_steps == 40
    rows = _rows(out / "metrics.csv")
    assert [int(r["labels"]) for r in rows] == [0, 8, 16]  # the teacher's labels only
    assert int(rows[2]["usable_labels"]) >= 8 + 8  # round 2's fit used the demo pairs too
    assert len(_rows(out / "labels.csv")) == 16


def test_a_run_from_before_a_setting_existed_still_resumes(demos_file, tmp_path):
    import json

    out = tmp_path / "old"

    with pytest.raises(KeyboardInterrupt):
        run(_config(demos_file), out, log=stop_in_round_2)
    saved = json.loads((out / "config.json").read_text())
    del saved["demo_prefs"]  # as written before the setting existed
    (out / "config.json").write_text(json.dumps(saved))
    lines = []
    run(_config(demos_file), out, log=lines.append)
    assert lines[0].startswith("resuming")
    with pytest.raises(RuntimeError, match="demo_prefs"):
        run(_config(demos_file, demo_prefs=2), out)


def test_annealed_learning_rate_falls_with_the_run_steps_across_rounds():
    from trainer.ppo import PPOConfig, finetune, new_bundle
    from trainer.run import anneal_learning_rate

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


def _segment(true_return: float, r: int):
    import numpy as np

    from trainer.types import Segment

    n = 10
    return Segment(np.zeros((n, 11)), np.zeros((n, 3)), np.full(n, true_return / n), np.zeros((n, 6)),
                   np.zeros((n, 6)), "Hopper-v5", meta={"round": r})  # fmt: skip


class _TrueReturnModel:
    """A stand-in reward model that scores a segment by its true return."""

    def predicted_returns(self, segments):
        import numpy as np

        return np.array([s.true_return for s in segments])


@pytest.mark.parametrize("newer,older,rolled_back", [(5.0, 50.0, True), (50.0, 49.0, False)])
def test_rollback_continues_from_the_previous_policy_when_the_new_one_scores_clearly_worse(
    tmp_path, newer, older, rolled_back
):
    import numpy as np
    import torch

    from trainer.ppo import PPOConfig, new_bundle
    from trainer.run import LabelledData, Run

    config = RunConfig(env_id="Hopper-v5", rollback=True, n_envs=2, ppo_n_steps=256)
    run_ = Run(config, tmp_path / "run", log=lambda line: None)
    ppo = PPOConfig(n_envs=2, n_steps=256)
    older_policy = new_bundle("Hopper-v5", seed=1, config=ppo)
    older_policy.save(run_.ckpt_dir / "round_001")  # the policy round 2's segments came from
    current = new_bundle("Hopper-v5", seed=2, config=ppo)  # after round 2: round 3's segments
    current.model.num_timesteps = 200_000
    data = LabelledData()
    rng = np.random.default_rng(0)
    for r, base in ((2, older), (3, newer)):
        segs = [_segment(base + float(rng.normal()), r) for _ in range(8)]
        data.add_round(r, segs, [(0, 1), (2, 3), (4, 5), (6, 7)], ["left"] * 4, rng, 0.0, run_.segments_dir)
    out = run_._maybe_roll_back(3, current, _TrueReturnModel(), data)
    want = older_policy if rolled_back else current
    for p, q in zip(out.model.policy.parameters(), want.model.policy.parameters()):
        assert torch.equal(p, q)
    assert out.model.num_timesteps == 200_000  # the discarded round's steps still count
    decision = _rows(tmp_path / "run" / "rollbacks.csv")[-1]
    assert decision["round"] == "3" and decision["rolled_back"] == str(int(rolled_back))
    older_policy.close()
    out.close()


def test_a_run_with_rollback_decides_every_round_from_the_third(demos_file, tmp_path):
    run(_config(demos_file, rounds=3, labels=24, rollback=True), tmp_path / "rb")
    decisions = _rows(tmp_path / "rb" / "rollbacks.csv")
    assert [d["round"] for d in decisions] == ["3"]
    rows = _rows(tmp_path / "rb" / "metrics.csv")
    assert [r["round"] for r in rows] == ["0", "1", "2", "3"]
    assert int(rows[3]["env_steps"]) > int(rows[2]["env_steps"])  # steps keep counting either way


def test_random_action_states_widen_the_policys_observation_statistics(demos_file, tmp_path):
    import pickle

    import numpy as np

    from trainer.rollout import random_action_states

    states = random_action_states("Hopper-v5", 500, seed=0)
    assert states.shape == (500, 11)
    assert (states[:, 0] < 0.8).any()  # random actions fall over: the states a fall leads to are in
    # The bundled expert's demos, five 60-step windows: the paper's "few" regime.
    few = dict(method="bc_only", demos=None, n_demo_segments=5, demo_segment_len=60)
    run(_config(demos_file, **few), tmp_path / "narrow")
    run(_config(demos_file, **few, norm_random_steps=500), tmp_path / "wide")

    def normaliser(name):
        with open(tmp_path / name / "checkpoints" / "round_000" / "vecnormalize.pkl", "rb") as f:
            return pickle.load(f)

    narrow, wide = normaliser("narrow"), normaliser("wide")
    # The torso angle (dim 1) had the 0.05 floor from the demos alone; random falls widen it.
    assert np.sqrt(narrow.obs_rms.var[1]) == pytest.approx(0.05, rel=0.01) and np.sqrt(wide.obs_rms.var[1]) > 0.2
    # What the policy sees of a fall: no longer inputs of many standard deviations.
    fallen = random_action_states("Hopper-v5", 300, seed=1)
    z_narrow = np.abs(narrow.normalize_obs(fallen)).mean()
    z_wide = np.abs(wide.normalize_obs(fallen)).mean()
    assert z_wide < 0.5 * z_narrow, (z_wide, z_narrow)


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
    with pytest.raises(ValueError, match="reward_disagreement"):
        RunConfig(reward_disagreement=-0.5)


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


def test_a_segment_says_where_the_true_episode_ended():
    """Random actions tip the Hopper over within a few dozen steps. Every segment cut
    after that carries ``fell_at``, the first of its steps the true env would not have
    run, and the training env pays nothing from there."""
    import numpy as np

    from trainer.rollout import collect_segments

    rng = np.random.default_rng(0)
    segs = collect_segments(lambda obs: rng.uniform(-1, 1, (len(obs), 3)), "Hopper-v5", 6, seed=3, seg_len=40, horizon=400)
    fallen = [s for s in segs if "fell_at" in s.meta]
    assert fallen, "a random Hopper should fall within 400 steps"
    for s in fallen:
        k = s.meta["fell_at"]
        assert 0 <= k < s.n_steps
        assert (s.true_rewards[k:] == 0).all()
        assert k == 0 or (s.true_rewards[:k] != 0).all()  # the healthy bonus is paid until the fall
    assert any(s.meta["fell_at"] > 0 for s in fallen)  # the segment the fall happens in


def test_the_policy_is_also_picked_by_the_reward_ppo_trained_on(demos_file, tmp_path):
    """With a low reward after the fall, a checkpoint whose episodes fall scores what PPO
    was told such steps are worth, over episodes as long as the evaluation's; the raw
    model's pick stays beside it. A run finished before this pick existed gets it on its
    next start, its raw pick unchanged."""
    import numpy as np

    from trainer.reward_model import RewardModel
    from trainer.run import ppo_reward_returns
    from trainer.types import Segment

    out = tmp_path / "run"
    cfg = _config(demos_file, fallen_learned_reward=-3.0, skip_fallen_windows=True)
    run(cfg, out)
    sel = json.loads((out / "selection.json").read_text())
    pick = sel["ppo_reward_pick"]
    assert len(pick["scores"]) == len(sel["scores"]) == 3 and len(pick["falls_per_round"]) == 3
    assert pick["episode_steps"] == 1000  # the true env's limit: a policy may fall after the 400 training steps
    assert pick["round"] == int(np.argmax(pick["scores"])) and pick["true_return_mean"] > 0
    # The score: the model's normalised reward until the fall, −3 from it on.
    model = RewardModel.load(out / "checkpoints" / "round_002" / "reward_model")
    seg = Segment.synthetic(np.random.default_rng(0), 50)
    fell = Segment.synthetic(np.random.default_rng(0), 50, fell_at=20)
    before = model.step_rewards(seg.obs, seg.actions)[:20].sum()
    standing, falling = ppo_reward_returns(model, [seg, fell], fallen_reward=-3.0)
    assert falling == pytest.approx(before - 3.0 * 30, rel=1e-5)
    assert standing == pytest.approx(model.step_rewards(seg.obs, seg.actions).sum(), rel=1e-5)
    # Without the fallen reward the two picks agree, and none is added.
    plain = tmp_path / "plain"
    run(_config(demos_file), plain)
    assert "ppo_reward_pick" not in json.loads((plain / "selection.json").read_text())
    # A selection from before: the next start adds the pick and keeps the rest.
    del sel["ppo_reward_pick"]
    (out / "selection.json").write_text(json.dumps(sel))
    lines = []
    run(cfg, out, log=lines.append)
    again = json.loads((out / "selection.json").read_text())
    assert again["ppo_reward_pick"]["scores"] == pytest.approx(pick["scores"], rel=1e-4)
    assert again["round"] == sel["round"] and again["scores"] == pytest.approx(sel["scores"], rel=1e-5)
    assert any("reward PPO trained on" in line for line in lines)
    # One from before the whole-episode roll-outs (400 steps) is made again too.
    sel["ppo_reward_pick"] = dict(pick, episode_steps=None)
    (out / "selection.json").write_text(json.dumps(sel))
    run(cfg, out)
    assert json.loads((out / "selection.json").read_text())["ppo_reward_pick"]["episode_steps"] == 1000
