"""Round 2g's candidates and its two-grid mean, without the corpora."""

import numpy as np
import two_grid
from relaxed_offset import trajectories


def test_both_modes_at_every_offset_the_shipped_model_first():
    names = two_grid.candidates()
    assert names[0] == two_grid.REFERENCE == "one|1.0"
    assert len(names) == len(set(names)) == len(two_grid.MODES) * len(two_grid.OFFSETS)


def test_two_grids_are_the_mean_posterior_and_one_grid_is_the_evaluation_one():
    table = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32)  # two words, relaxed
    at = {two_grid.PAIR: np.array([[4.0, 0.0, 0.0]]), two_grid.EVAL: np.array([[0.0, 4.0, 0.0]])}
    one = two_grid.outputs(at, table, "one", 0.0)
    np.testing.assert_allclose(one, trajectories(at[two_grid.EVAL], table, 0.0))
    two = two_grid.outputs(at, table, "two", 0.0)
    np.testing.assert_allclose(two[0, 0], two[0, 1], atol=1e-6)  # the grids disagree evenly
    assert 0.0 < two[0, 0] < one[0, 1]
    later = (two_grid.PAIR + two_grid.SHIFT, two_grid.EVAL + two_grid.SHIFT)
    shifted = {o + two_grid.SHIFT: v for o, v in at.items()}
    np.testing.assert_allclose(two_grid.outputs(shifted, table, "two", 0.0, later), two)
