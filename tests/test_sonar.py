"""Sonar geometry: a wall at a known range and bearing lights the right bins; nothing beyond the
range or outside the aperture; structures hide what is behind them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmnav.services.sim.geometry import WorldGeometry
from vmnav.services.sim.sonar import SonarModel
from vmnav.shared.config import SonarConfig
from vmnav.shared.world import World

CLEAN = SonarConfig(sigma_range_m=0.0, sigma_bearing_rad=0.0, speckle=False, noise_level=0.0,
                    clutter_per_image=0.0, spread_beams=0.0, spread_bins=0.0)


def _world(*structures) -> World:
    return World.model_validate({
        "name": "t", "bounds_m": [-100, -100, 100, 100], "start": {"x_m": 0, "y_m": 0},
        "goals": [[1, 1], [2, 2], [3, 3]], "explore": [[0, 0], [1, 0]],
        "structures": list(structures)})


def _sonar(world: World, cfg: SonarConfig = CLEAN) -> SonarModel:
    return SonarModel(cfg, WorldGeometry(world), np.random.default_rng(0))


def _bin_of(cfg: SonarConfig, r: float) -> int:
    return int((r - cfg.range_min_m) / ((cfg.range_max_m - cfg.range_min_m) / cfg.n_bins))


def test_a_wall_ahead_lights_the_bins_at_its_range_in_the_beams_that_see_it():
    # a wall across the bow at x = 12 m, from y = -3 to y = +5 (port is +y)
    wall = {"kind": "polygon", "points": [[12, -3], [13, -3], [13, 5], [12, 5]]}
    sonar = _sonar(_world(wall))
    image = sonar.render(0.0, 0.0, 0.0)
    lit_rows, lit_cols = np.nonzero(image)
    bearings = sonar.bearings[lit_cols]
    ranges = 12.0 / np.cos(bearings)
    assert set(lit_rows) <= {_bin_of(CLEAN, r) + d for r in ranges for d in (-1, 0, 1)}
    assert bearings.min() == pytest.approx(math.atan2(-3, 12), abs=0.03)
    assert bearings.max() == pytest.approx(math.atan2(5, 12), abs=0.03)
    straight = np.argmin(np.abs(sonar.bearings))
    assert image[_bin_of(CLEAN, 12.0), straight] > 150  # normal incidence: a strong return


def test_heading_rotates_the_picture():
    wall = {"kind": "polygon", "points": [[-1, 10], [1, 10], [1, 11], [-1, 11]]}  # due north
    sonar = _sonar(_world(wall))
    east = sonar.render(0.0, 0.0, 0.0)  # facing east: the wall is 90 deg to port, outside
    north = sonar.render(0.0, 0.0, math.pi / 2)
    assert east.max() == 0
    cols = np.nonzero(north.max(axis=0))[0]
    assert np.all(np.abs(sonar.bearings[cols]) < 0.12)


def test_nothing_beyond_the_range_or_outside_the_aperture():
    far = {"kind": "polygon", "points": [[31, -20], [32, -20], [32, 20], [31, 20]]}  # 31 m ahead
    behind = {"kind": "circle", "center": [-10, 0], "radius_m": 2.0}
    abeam = {"kind": "circle", "center": [1.0, -10.0], "radius_m": 0.5}  # 84 deg to starboard
    image = _sonar(_world(far, behind, abeam)).render(0.0, 0.0, 0.0)
    assert image.max() == 0


def test_a_structure_hides_what_is_behind_it():
    wall = {"kind": "polygon", "points": [[20, -10], [21, -10], [21, 10], [20, 10]]}
    pile = {"kind": "circle", "center": [10, 0], "radius_m": 1.0}
    sonar = _sonar(_world(wall, pile))
    image = sonar.render(0.0, 0.0, 0.0)
    straight = np.argmin(np.abs(sonar.bearings))
    assert image[_bin_of(CLEAN, 9.0), straight] > 0  # the pile's face
    assert image[_bin_of(CLEAN, 20.0) - 2: _bin_of(CLEAN, 20.0) + 3, straight].max() == 0
    side = np.argmin(np.abs(sonar.bearings - 0.3))  # beside the pile, the wall is seen
    assert image[_bin_of(CLEAN, 20.0 / math.cos(sonar.bearings[side])), side] > 0


def test_noise_speckle_and_clutter_are_seeded():
    wall = {"kind": "polygon", "points": [[12, -3], [13, -3], [13, 5], [12, 5]]}
    world = _world(wall)
    a = _sonar(world, SonarConfig()).render(0.0, 0.0, 0.0)
    b = _sonar(world, SonarConfig()).render(0.0, 0.0, 0.0)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.uint8 and a.shape == (SonarConfig().n_bins, SonarConfig().n_beams)
    assert 2.0 < a[:40].mean() < 12.0  # background around the configured noise level
