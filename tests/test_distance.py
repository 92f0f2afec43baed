"""shared/distance.py: the compiled exact distance transform against scipy's."""

import numpy as np
import pytest
from scipy import ndimage

from vmnav.shared.distance import edt


def test_edt_is_scipys_value_for_value():
    # random grids of every density, thin and single-row ones, and obstacles on the edges:
    # the same float64 distances, not merely close ones
    rng = np.random.default_rng(7)
    for _trial in range(300):
        shape = (int(rng.integers(1, 70)), int(rng.integers(1, 70)))
        free = rng.random(shape) > rng.choice([0.001, 0.01, 0.1, 0.5, 0.95])
        if free.all():
            free[rng.integers(shape[0]), rng.integers(shape[1])] = False
        assert np.array_equal(edt(free), ndimage.distance_transform_edt(free))


def test_edt_of_one_obstacle_is_the_distance_to_it():
    free = np.ones((9, 12), bool)
    free[2, 3] = False
    rows, cols = np.indices(free.shape)
    assert np.array_equal(edt(free), np.sqrt((rows - 2) ** 2 + (cols - 3) ** 2))
    assert edt(np.zeros((3, 4), bool)).max() == 0.0
    with pytest.raises(ValueError, match="2-D"):
        edt(np.ones(5, bool))
