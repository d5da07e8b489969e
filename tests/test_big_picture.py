"""Comparisons of training runs: steps to threshold, area under the curve, spread, seeds."""

import numpy as np
import pytest

from rlcourse import big_picture as bp
from rlcourse.core import TrainResult


def test_moving_mean_averages_over_what_exists_then_over_the_window():
    steps, mean = bp.moving_mean([(10, 1.0), (20, 3.0), (30, 5.0), (40, 7.0)], window=2)
    assert steps.tolist() == [10, 20, 30, 40]
    assert mean.tolist() == [1.0, 2.0, 4.0, 6.0]


def test_steps_to_threshold_needs_a_full_window():
    history = [(100, 500.0)] + [(100 * (i + 2), 0.0) for i in range(5)] + [
        (800 + 100 * i, 500.0) for i in range(3)]
    # A single lucky first episode must not count: the window of 3 is full only from episode 3.
    assert bp.steps_to_threshold(history, 475, window=3) == 1000
    assert bp.steps_to_threshold(history, 501, window=3) is None


def test_area_under_curve_of_a_constant_curve_is_that_constant():
    history = [(s, 7.0) for s in range(50, 1001, 50)]
    assert bp.area_under_curve(history, 1000) == pytest.approx(7.0)


def test_area_under_curve_rewards_learning_sooner():
    early = [(s, 0.0 if s < 200 else 10.0) for s in range(10, 1001, 10)]
    late = [(s, 0.0 if s < 800 else 10.0) for s in range(10, 1001, 10)]
    assert bp.area_under_curve(early, 1000, window=1) == pytest.approx(8.0)
    assert bp.area_under_curve(late, 1000, window=1) == pytest.approx(2.0)


def test_area_under_curve_rejects_an_empty_history():
    with pytest.raises(ValueError, match="empty"):
        bp.area_under_curve([], 100)


def test_spread_summarises_and_rejects_nan():
    s = bp.spread([3.0, 1.0, 2.0])
    assert (s.min, s.median, s.max, s.n) == (1.0, 2.0, 3.0, 3)
    assert s.std == pytest.approx(np.std([1, 2, 3]))
    with pytest.raises(ValueError, match="finite"):
        bp.spread([1.0, float("nan")])


def fake_train(env_id, total_steps, seed=0):
    """A 'trainer' whose policy always pushes right and whose history depends on the seed."""
    history = [(s, float(seed * 100 + s // 10)) for s in range(10, total_steps + 1, 10)]
    return TrainResult(act=lambda obs: 1, history=history)


def test_run_seeds_and_summarize_on_a_real_environment():
    runs = bp.run_seeds(fake_train, "CartPole-v1", 100, seeds=[0, 1, 2], eval_episodes=3)
    assert [r.seed for r in runs] == [0, 1, 2]
    # Always pushing right fails CartPole within a few dozen steps.
    assert all(r.final_returns.shape == (3,) and r.final_returns.max() < 60 for r in runs)
    row = bp.summarize(runs, threshold=105, total_steps=100, window=2)
    assert (row["seeds"], row["reached"]) == (3, 2)  # seed 0 never reaches 105
    assert row["steps_to_threshold"].min == 20  # seed 2: first full window at step 20
    assert row["steps_to_threshold"].max == 60  # seed 1: (105 + 106) / 2 at step 60
    assert row["seconds"].n == 3
