import copy
import csv

import numpy as np
import pytest
import torch

from app.contract.choices import preference_target
from trainer.reward_model import (
    RewardModel,
    RewardModelConfig,
    pair_disagreement,
    return_correlation,
    select_pairs,
)
from trainer.teachers import make_teacher




def _oracle_prefs(segments, n_pairs, rng):
    teacher = make_teacher("oracle")
    prefs = []
    for _ in range(n_pairs):
        i, j = (int(v) for v in rng.choice(len(segments), 2, replace=False))
        target = preference_target(teacher.label(segments[i].true_rewards, segments[j].true_rewards, rng), i, j)
        if target is not None:
            prefs.append(target)
    return prefs


def _model(seed=0, **kw):
    return RewardModel(RewardModelConfig(obs_dim=4, act_dim=2, **kw), seed=seed)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, make_segments):
    rng = np.random.default_rng(0)
    train_segs = make_segments(300, seed=1)
    prefs = _oracle_prefs(train_segs, 300, rng)
    val_mask = rng.random(len(prefs)) < 0.25
    model = _model()
    log = tmp_path_factory.mktemp("rm") / "fit.csv"
    report = model.fit(train_segs, prefs, rng=rng, val_mask=val_mask, epochs=40, log_path=log)
    return model, report, log, train_segs


def test_learns_the_true_reward_from_oracle_preferences(fitted, make_segments):
    model, report, _, _ = fitted
    assert report.val_acc > 0.85
    fresh = make_segments(100, seed=99)  # segments no label was about
    assert return_correlation(model, fresh) > 0.85


def test_logs_validation_accuracy_and_loss_per_epoch(fitted):
    _, report, log, _ = fitted
    with log.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 40
    assert float(rows[-1]["val_acc"]) == pytest.approx(report.val_acc)
    assert float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert report.n_val > 0 and report.n_train > 0


def test_noise_model_bounds_the_preference_probability():
    model = _model()
    probs = model.preference_probs(torch.tensor([1e4, -1e4, 0.0]), torch.tensor([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(probs.numpy(), [0.95, 0.05, 0.5], atol=1e-6)


def test_normalised_reward_is_standardised_and_frozen(fitted):
    model, _, _, segs = fitted
    mean, std = model.update_normalization(segs[:30])
    obs = np.concatenate([s.obs for s in segs[:30]])
    act = np.concatenate([s.actions for s in segs[:30]])
    r = model.step_rewards(obs, act)
    assert abs(r.mean()) < 1e-3 and r.std() == pytest.approx(1.0, rel=1e-3)
    # Scoring other data does not move the statistics.
    model.step_rewards(obs * 3, act)
    assert float(model.net.out_mean) == pytest.approx(mean)
    np.testing.assert_allclose(model.step_rewards(obs, act), r)
    np.testing.assert_allclose(model.step_rewards(obs, act, normalized=False), r * std + mean, rtol=1e-4, atol=1e-4)


def test_members_are_bootstrapped_and_disagree(fitted):
    model, _, _, segs = fitted
    returns = model.member_returns(segs)
    assert returns.shape == (3, len(segs))
    assert np.abs(returns[0] - returns[1]).max() > 1e-3


def test_disagreement_selection_picks_higher_variance_pairs(make_segments):
    rng = np.random.default_rng(3)
    segs = make_segments(60, seed=5)
    model = _model()
    model.fit(segs, _oracle_prefs(segs, 40, rng), rng=rng, epochs=10)  # a little data: members differ
    chosen = select_pairs(model, segs, 20, rng=np.random.default_rng(4), strategy="disagreement")
    uniform = select_pairs(model, segs, 20, rng=np.random.default_rng(4), strategy="uniform")
    assert len(chosen) == len(uniform) == 20
    assert len({tuple(sorted(p)) for p in chosen}) == 20
    assert pair_disagreement(model, segs, chosen).mean() > 2 * pair_disagreement(model, segs, uniform).mean()
    # Excluded pairs never come back, in either order.
    exclude = {tuple(p) for p in chosen}
    again = select_pairs(model, segs, 20, rng=np.random.default_rng(4), exclude=exclude)
    assert not {(i, j) for i, j in again} & exclude and not {(j, i) for i, j in again} & exclude


def test_weight_decay_rises_when_validation_loss_runs_away(make_segments):
    rng = np.random.default_rng(0)
    segs = make_segments(40, seed=7)
    # Random labels: the model can only memorise, so validation loss exceeds 1.5× training loss.
    prefs = [(int(i), int(j), float(rng.integers(2))) for i, j in rng.integers(0, 40, size=(40, 2)) if i != j]
    val = np.arange(len(prefs)) % 3 == 0
    model = _model(hidden=(128, 128), lr=3e-3, l2_init=1e-3)
    model.fit(segs, prefs, rng=rng, val_mask=val, epochs=60)
    assert model.l2.min() > 1e-2


def test_save_and_load_round_trip(tmp_path, fitted):
    model, _, _, segs = fitted
    model.update_normalization(segs)
    model.save(tmp_path / "rm")
    loaded = RewardModel.load(tmp_path / "rm")
    obs, act = segs[0].obs, segs[0].actions
    np.testing.assert_allclose(loaded.step_rewards(obs, act), model.step_rewards(obs, act), rtol=1e-6)
    np.testing.assert_allclose(loaded.l2, model.l2)
    with pytest.raises(FileNotFoundError, match="reward_model.json"):
        RewardModel.load(tmp_path / "nothing")


def test_the_members_disagree_more_off_the_labelled_states(fitted):
    """``step_disagreement``: the members' spread, each member standardised on the recent
    segments: small on the labelled states, large where the members extrapolate apart."""
    model, _, _, segs = fitted
    model = copy.deepcopy(model)
    model.update_normalization(segs[:30])
    obs = np.concatenate([s.obs for s in segs[:30]])
    act = np.concatenate([s.actions for s in segs[:30]])
    near = model.step_disagreement(obs, act)
    far = model.step_disagreement(obs * 10, act)
    assert near.mean() < 0.5 and far.mean() > 3 * near.mean()
    # Bradley-Terry leaves each member's offset free: shifting one member's rewards by a
    # constant changes nothing once the statistics are refreshed.
    with torch.no_grad():
        model.net.layers[-1].bias[0] += 5.0
    model.update_normalization(segs[:30])
    np.testing.assert_allclose(model.step_disagreement(obs, act), near, atol=1e-4)


def test_a_model_saved_before_the_member_statistics_still_loads(tmp_path, fitted):
    model, _, _, segs = fitted
    model.save(tmp_path / "rm")
    weights = torch.load(tmp_path / "rm" / "reward_model.pt", weights_only=True)
    old = {k: v for k, v in weights.items() if not k.startswith("member_")}
    torch.save(old, tmp_path / "rm" / "reward_model.pt")
    loaded = RewardModel.load(tmp_path / "rm")
    obs, act = segs[0].obs, segs[0].actions
    np.testing.assert_allclose(loaded.step_rewards(obs, act), model.step_rewards(obs, act), rtol=1e-6)
    # A weights file that is not this model's is still refused.
    torch.save({k: v for k, v in old.items() if k != "in_mean"}, tmp_path / "rm" / "reward_model.pt")
    with pytest.raises(ValueError, match="in_mean"):
        RewardModel.load(tmp_path / "rm")


def test_fit_refuses_no_usable_labels(make_segments):
    with pytest.raises(ValueError, match="cant_tell"):
        _model().fit(make_segments(4, seed=0), [], rng=np.random.default_rng(0))


def test_weights_leave_a_flipping_labellers_labels_out_of_the_fit(make_segments):
    """Half the labels come from a labeller who flips every answer: fitted on all of them
    alike, the model learns little; with that labeller's weight at 0 it learns the reward."""
    rng = np.random.default_rng(3)
    segs = make_segments(200, seed=5)
    good = _oracle_prefs(segs, 150, rng)
    flipped = [(a, b, 1.0 - y) for a, b, y in _oracle_prefs(segs, 150, rng)]
    prefs = good + flipped
    fresh = make_segments(100, seed=98)
    plain = _model(seed=1)
    plain.fit(segs, prefs, rng=np.random.default_rng(0), epochs=30)
    weighted = _model(seed=1)
    weights = [1.0] * len(good) + [0.0] * len(flipped)
    weighted.fit(segs, prefs, rng=np.random.default_rng(0), weights=weights, epochs=30)
    assert return_correlation(weighted, fresh) > 0.8
    assert return_correlation(weighted, fresh) > return_correlation(plain, fresh) + 0.3


def test_a_down_weighted_labeller_counts_less_in_validation_too(make_segments):
    rng = np.random.default_rng(4)
    segs = make_segments(120, seed=6)
    good = _oracle_prefs(segs, 100, rng)
    flipped = [(a, b, 1.0 - y) for a, b, y in _oracle_prefs(segs, 100, rng)]
    prefs = good + flipped
    val = [i % 4 == 0 for i in range(len(prefs))]
    weights = [1.0] * 100 + [0.05] * 100
    report = _model(seed=2).fit(segs, prefs, rng=np.random.default_rng(0), val_mask=val, weights=weights, epochs=30)
    plain = _model(seed=2).fit(segs, prefs, rng=np.random.default_rng(0), val_mask=val, epochs=30)
    # Validation is scored mostly on the good labeller's answers, which the weighted model
    # agrees with; scored alike, half of the held-out answers are flipped.
    assert plain.val_acc < 0.6
    assert report.val_acc > plain.val_acc + 0.15
    assert report.n_train == 150 and report.n_val == 50


def test_fit_refuses_bad_weights(make_segments):
    segs = make_segments(20, seed=0)
    prefs = _oracle_prefs(segs, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="finite numbers >= 0"):
        _model().fit(segs, prefs, rng=np.random.default_rng(0), weights=[1.0] * (len(prefs) - 1))
    with pytest.raises(ValueError, match="finite numbers >= 0"):
        _model().fit(segs, prefs, rng=np.random.default_rng(0), weights=[-1.0] * len(prefs))
    with pytest.raises(ValueError, match="weighs 0"):
        _model().fit(segs, prefs, rng=np.random.default_rng(0), weights=[0.0] * len(prefs))
