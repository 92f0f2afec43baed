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


def test_a_recording_of_another_versions_config_is_a_clear_error(tmp_path):
    # a config field this vmnav does not know (a newer vmnav wrote it): an error that names the
    # field and the cause, from the CLI a message and a non-zero exit, no traceback
    import json

    import pytest

    from vmnav.shared.analysis import recorded_config
    from vmnav.shared.config import load_config
    from vmnav.shared.errors import RecordingError
    from vmnav.shared.recording import RecordingWriter

    from .conftest import run_cli

    data = json.loads(load_config().to_json())
    data["slam"]["loop_future_option_m"] = 1.0
    path = tmp_path / "newer.mcap"
    RecordingWriter(path, {"vmnav.config": {"json": json.dumps(data)}}).close()
    with pytest.raises(RecordingError, match="slam.loop_future_option_m"):
        recorded_config(path)
    proc = run_cli("loops", str(path))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "another version of vmnav" in proc.stderr
    good = tmp_path / "good.mcap"
    RecordingWriter(good, {"vmnav.config": {"json": load_config().to_json()}}).close()
    assert recorded_config(good) == load_config()


def test_prior_views_counts_the_keyframes_near_a_prior_one_and_those_in_its_heading():
    from vmnav.shared.loop_audit import prior_views

    prior = [(0.0, 0.0, math.radians(179.0)), (100.0, 0.0, 0.0)]
    own = [(5.0, 0.0, math.radians(-179.0)),  # near the first, 2 deg across the wrap
           (0.0, 12.0, 0.0),  # near the first, turned 179 deg
           (100.0, 14.9, math.radians(29.0)),  # near the second, 29 deg
           (50.0, 0.0, 0.0)]  # near none
    v = prior_views(np.array(prior + own), 2, 15.0, 30.0)
    assert (v.keyframes, v.near, v.in_heading) == (4, 3, 2)
    assert prior_views(np.array(prior + own), 2, 15.0, 1.0).in_heading == 0
    assert prior_views(np.array(own), 0, 15.0, 30.0).near == 0
