"""The pick of the policy to ship (``trainer.loop.pick``): segments say where the true
episode ended, and the policy is also picked by the reward PPO trained on."""

import json

import pytest

from tests.trainer.loop.support import _config
from trainer.run import run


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

    from trainer.loop.pick import ppo_reward_returns
    from trainer.reward_model import RewardModel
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
