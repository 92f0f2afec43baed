"""The planar geometry helpers every service shares: polyline lengths and the rotation of a pose
covariance from the body frame into `map`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vmnav.shared.geometry import arc_lengths, covariance_to_map, polyline_length, segment_lengths


def test_polyline_lengths_of_an_l_shaped_path():
    path = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]])
    assert segment_lengths(path).tolist() == [5.0, 0.0, 6.0]
    assert arc_lengths(path).tolist() == [0.0, 5.0, 5.0, 11.0]
    assert polyline_length(path) == 11.0


def test_a_single_point_or_none_has_no_length():
    for path in (np.array([[2.0, 3.0]]), np.zeros((0, 2))):
        assert polyline_length(path) == 0.0
        assert len(segment_lengths(path)) == 0
    assert arc_lengths(np.array([[2.0, 3.0]])).tolist() == [0.0]


def test_lengths_accept_lists_of_pairs():
    assert polyline_length([(0, 0), (1, 0), (1, 1)]) == 2.0


def test_covariance_to_map_rotates_the_position_block_only():
    # an along-track variance of 4 m^2, across 1 m^2, heading north: in map, x is across
    body = np.diag([4.0, 1.0, 0.01])
    cov = covariance_to_map(math.pi / 2, body)
    assert cov[0, 0] == pytest.approx(1.0) and cov[1, 1] == pytest.approx(4.0)
    assert cov[2, 2] == 0.01 and cov[0, 1] == pytest.approx(0.0, abs=1e-12)
    # the determinant (the uncertainty's volume) does not depend on the frame
    assert np.linalg.det(cov) == pytest.approx(np.linalg.det(body))


def test_covariance_to_map_keeps_the_yaw_coupling_with_position():
    body = np.array([[1.0, 0.0, 0.1], [0.0, 1.0, 0.0], [0.1, 0.0, 0.01]])
    cov = covariance_to_map(math.pi / 2, body)
    # along-track (body x) is map y at a heading of 90 deg: the coupling moves with it
    assert cov[1, 2] == pytest.approx(0.1) and cov[0, 2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(cov, cov.T)


def test_covariance_to_map_of_many_headings_equals_one_at_a_time():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 3, 3))
    body = a @ a.transpose(0, 2, 1)
    yaw = rng.uniform(-math.pi, math.pi, 5)
    many = covariance_to_map(yaw, body)
    assert many.shape == (5, 3, 3)
    for k in range(5):
        np.testing.assert_allclose(many[k], covariance_to_map(float(yaw[k]), body[k]),
                                   rtol=1e-12, atol=1e-12)
