"""The SLAM report's figures that separate the anchor's heading from the rest of the error."""

import math

import numpy as np

from vmnav.shared.analysis import aligned_rmse_m, rotation_floor_m


def _turn(xy, about, angle):
    c, s = math.cos(angle), math.sin(angle)
    return (xy - about) @ np.array([[c, -s], [s, c]]).T + about


def _route():
    rng = np.random.default_rng(3)
    return np.cumsum(rng.normal(0.0, 3.0, (300, 2)), axis=0) + [100.0, 50.0]


def test_a_map_turned_about_its_start_has_the_rotation_floor_as_its_rmse_and_no_ate():
    truth = _route()
    angle = math.radians(1.5)
    est = _turn(truth, truth[0], angle)
    rmse = float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1))))
    assert rmse > 0.5
    assert math.isclose(rotation_floor_m(truth, angle), rmse, rel_tol=1e-9)
    assert math.isclose(rotation_floor_m(truth, -angle), rmse, rel_tol=1e-9)
    # turned and shifted, the best rigid fit takes it all out
    assert aligned_rmse_m(est + [4.0, -2.0], truth) < 1e-9


def test_the_ate_keeps_what_no_rigid_motion_explains():
    truth = _route()
    rng = np.random.default_rng(8)
    noise = rng.normal(0.0, 0.5, truth.shape)
    est = _turn(truth, truth[0], 0.05) + noise
    raw = float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1))))
    ate = aligned_rmse_m(est, truth)
    assert ate < raw
    # the noise's own RMSE (0.5 m per axis), up to what a fit of 3 parameters absorbs
    assert 0.6 < ate < 0.75
    # a mirror image is not a rigid motion: the fit may not reflect
    assert aligned_rmse_m(truth * [1.0, -1.0], truth) > 10.0
