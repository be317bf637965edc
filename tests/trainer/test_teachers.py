import numpy as np
import pytest

from app.contract.choices import CHOICES, preference_target
from trainer.teachers import PRESETS, make_teacher


def _pair(ret_left: float, ret_right: float, steps: int = 10) -> tuple[np.ndarray, np.ndarray]:
    return np.full(steps, ret_left / steps), np.full(steps, ret_right / steps)


def test_label_semantics_are_pinned_to_the_left_clip():
    assert preference_target("left", 7, 9) == (7, 9, 1.0)
    assert preference_target("right", 7, 9) == (7, 9, 0.0)
    assert preference_target("equal", 7, 9) == (7, 9, 0.5)
    assert preference_target("cant_tell", 7, 9) is None
    assert preference_target("skip", 7, 9) is None
    with pytest.raises(ValueError, match="cant_tell"):
        preference_target("dunno", 1, 2)


def test_slightly_better_is_a_soft_target_and_only_left_or_right_has_a_strength():
    assert preference_target("left", 7, 9, "slightly") == (7, 9, 0.75)
    assert preference_target("right", 7, 9, "slightly") == (7, 9, 0.25)
    assert preference_target("left", 7, 9, "much") == (7, 9, 1.0)
    assert preference_target("right", 7, 9, "much") == (7, 9, 0.0)
    assert preference_target("left", 7, 9, "slightly", slight_target=0.6) == (7, 9, 0.6)
    with pytest.raises(ValueError, match="'equal' answers have no strength"):
        preference_target("equal", 7, 9, "slightly")
    with pytest.raises(ValueError, match="unknown strength 'very'"):
        preference_target("left", 7, 9, "very")


def test_presets_have_b_prefs_defaults():
    assert make_teacher("stoc").beta == 1.0
    assert make_teacher("mistake").eps_mistake == 0.1
    assert make_teacher("skip").eps_skip == 0.1
    assert make_teacher("equal").eps_equal == 0.1
    assert make_teacher("myopic").gamma == 0.9
    b_pref = {"oracle", "stoc", "mistake", "skip", "myopic", "equal"}
    assert set(PRESETS) - b_pref == {"random", "left", "flipper"}  # the careless ones, below


def test_oracle_picks_the_higher_return():
    rng = np.random.default_rng(0)
    t = make_teacher("oracle")
    assert t.label(*_pair(5.0, 3.0), rng) == "left"
    assert t.label(*_pair(-1.0, 2.0), rng) == "right"
    assert t.label(*_pair(2.0, 2.0), rng) == "equal"
    assert all(t.label(*_pair(1, 0), rng) in CHOICES for _ in range(3))


def test_mistake_teacher_flips_about_epsilon():
    rng = np.random.default_rng(1)
    t = make_teacher("mistake")
    answers = [t.label(*_pair(5.0, 3.0), rng) for _ in range(4000)]
    flip_rate = answers.count("right") / len(answers)
    assert 0.08 < flip_rate < 0.12


def test_skip_teacher_skips_pairs_below_its_threshold():
    rng = np.random.default_rng(0)
    t = make_teacher("skip")
    with pytest.raises(ValueError, match="set_margin"):
        t.label(*_pair(1.0, 2.0), rng)
    t.set_margin(100.0)  # threshold = 0.1 × 100 = 10
    assert t.label(*_pair(9.0, 5.0), rng) == "skip"
    assert t.label(*_pair(11.0, 5.0), rng) == "left"
    assert make_teacher("skip", thres_skip=3.0).label(*_pair(2.0, 1.0), rng) == "skip"


def test_equal_teacher_says_equal_within_threshold():
    rng = np.random.default_rng(0)
    t = make_teacher("equal")
    t.set_margin(50.0)  # threshold 5
    assert t.label(*_pair(20.0, 16.0), rng) == "equal"
    assert t.label(*_pair(20.0, 14.0), rng) == "left"


def test_myopic_teacher_weighs_the_end_of_the_segment():
    rng = np.random.default_rng(0)
    left = np.array([10.0] + [0.0] * 19)  # good start, flat end: return 10
    right = np.array([0.0] * 19 + [8.0])  # flat start, good end: return 8
    assert make_teacher("oracle").label(left, right, rng) == "left"
    assert make_teacher("myopic").label(left, right, rng) == "right"


def test_stochastic_teacher_follows_boltzmann_with_beta():
    rng = np.random.default_rng(2)
    left, right = _pair(1.0, 0.0)
    for beta in (1.0, 3.0):
        t = make_teacher("stoc", beta=beta)
        expected = 1.0 / (1.0 + np.exp(-beta * 1.0))
        assert t.prob_left(left, right) == pytest.approx(expected)
        answers = [t.label(left, right, rng) for _ in range(4000)]
        assert answers.count("left") / len(answers) == pytest.approx(expected, abs=0.03)


def test_unknown_teacher_or_knob_is_refused():
    with pytest.raises(ValueError, match="oracle"):
        make_teacher("perfect")
    with pytest.raises(ValueError, match="eps_mistake"):
        make_teacher("mistake", epsilon=0.2)


def test_careless_labellers_for_crowd_benchmarks():
    """random answers left about half the time whatever the clips, left always left,
    flipper always the worse clip."""
    rng = np.random.default_rng(0)
    better, worse = np.ones(10), np.zeros(10)
    answers = [make_teacher("random").label(better, worse, rng) for _ in range(400)]
    assert set(answers) == {"left", "right"} and 0.4 < answers.count("left") / 400 < 0.6
    assert {make_teacher("left").label(worse, better, rng) for _ in range(50)} == {"left"}
    assert {make_teacher("flipper").label(better, worse, rng) for _ in range(50)} == {"right"}
    assert {make_teacher("flipper").label(worse, better, rng) for _ in range(50)} == {"left"}
    with pytest.raises(ValueError, match="p_left is a probability"):
        make_teacher("random", p_left=1.5)
