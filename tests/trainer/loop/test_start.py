"""Round 0's policy (``trainer.loop.start``): random-action states widen the BC
policy's observation statistics."""

import pytest

from tests.trainer.loop.support import _config
from trainer.run import run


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
