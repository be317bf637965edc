"""The learning path on Humanoid-v5 (348-d observations, 17-d actions) at a tiny budget:
BC, segments of 1.5 s (100 steps), a reward fit, disagreement pairs, a PPO round, a clip."""

from __future__ import annotations

import numpy as np
import torch

from trainer.types import Demos

ENV = "Humanoid-v5"


def _random_demos(n_steps: int = 150) -> Demos:
    import gymnasium as gym

    env = gym.make(ENV)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    o, a, r, t = [], [], [], []
    for _ in range(n_steps):
        act = rng.uniform(-0.4, 0.4, size=env.action_space.shape).astype(np.float32)
        nxt, rew, term, trunc, _ = env.step(act)
        o.append(obs), a.append(act), r.append(rew), t.append(term)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return Demos(
        obs=np.array(o, np.float32), actions=np.array(a, np.float32), rewards=np.array(r, np.float32),
        terminals=np.array(t), episode_ends=np.array([n_steps]), meta={"env_id": ENV},
    )


def test_humanoid_bc_segments_reward_ppo_and_clip(tmp_path):
    from trainer.bc import BCConfig, clone
    from trainer.envs import segment_steps
    from trainer.ppo import PPOConfig, finetune
    from trainer.render import render_segment
    from trainer.reward_model import RewardModel, RewardModelConfig, select_pairs
    from trainer.rollout import collect_segments

    torch.set_num_threads(1)
    demos = _random_demos()
    bundle, report = clone(
        demos, ENV, tmp_path / "bc", seed=0, config=BCConfig(n_updates=30, batch_size=150, log_std_scaled=True),
        ppo_config=PPOConfig(n_envs=1, n_steps=128, batch_size=64),
    )
    assert report.train_loss < report.rows[0]["train_loss"]  # BC learned something
    # Humanoid's actions lie in [-0.4, 0.4]: the policy samples with std 0.37 × 0.4, not 0.37.
    std = bundle.model.policy.log_std.detach().exp().numpy()
    np.testing.assert_allclose(std, np.exp(-1.0) * 0.4, rtol=1e-5)
    seg_len = segment_steps(ENV)
    assert seg_len == 100
    segments = collect_segments(bundle.model, ENV, 4, seed=1, obs_normalizer=bundle.vecnorm, seg_len=seg_len)
    assert len(segments) == 4 and all(s.obs.shape == (seg_len, 348) for s in segments)
    model = RewardModel(RewardModelConfig(obs_dim=348, act_dim=17, n_members=2, epochs=3), seed=0)
    prefs = [(0, 1, 1.0 if segments[0].true_return > segments[1].true_return else 0.0), (2, 3, 0.5)]
    fit = model.fit(segments, prefs, rng=np.random.default_rng(0))
    assert np.isfinite(fit.train_loss)
    model.update_normalization(segments)
    pairs = select_pairs(model, segments, 2, rng=np.random.default_rng(0))
    assert len(pairs) == 2
    before = int(bundle.model.num_timesteps)
    finetune(bundle, model, ENV, 256, seed=0, value_warmup_timesteps=0, out_dir=tmp_path / "ppo")
    assert bundle.model.num_timesteps >= before + 256
    assert (tmp_path / "ppo" / "policy.zip").exists()
    mp4 = render_segment(segments[0], tmp_path / "clip.mp4")
    assert mp4.stat().st_size > 1000
    bundle.close()
