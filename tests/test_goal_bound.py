"""scripts/monocular_goal_bound.py: the cell means and PickCube's goal prior."""

import numpy as np
from script_loader import load_script


def _script():
    return load_script("monocular_goal_bound")


def test_each_goal_is_measured_against_its_cells_mean():
    goals = np.array([[0.0, 0, 0], [0.2, 0, 0], [1.0, 1, 1], [1.0, 1, 1], [5.0, 0, 0]])
    keys = np.array([[0, 0], [0, 0], [3, 1], [3, 1], [7, 7]])
    error, per_cell = _script().cell_mean_error(goals, keys)
    np.testing.assert_allclose(error, [0.1, 0.1, 0.0, 0.0, 0.0], atol=1e-12)
    assert per_cell == 2.0  # goals 0-3 share a cell with one other


def test_the_goal_prior_is_pickcubes():
    goals, radius = _script().goal_prior(10000, np.random.default_rng(0))
    assert goals.shape == (10000, 3) and radius == 0.025
    assert np.all(np.abs(goals[:, :2]) <= 0.1)
    assert goals[:, 2].min() >= 0.02 and goals[:, 2].max() <= 0.32
    assert goals[:, 2].max() - goals[:, 2].min() > 0.29  # the whole height range is drawn
