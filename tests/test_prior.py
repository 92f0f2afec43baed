"""A mission's prior: its compact copy beside the exploration gives the same prior as the recording,
is used instead of the recording, and is ignored once the recording changes or the copy is bad."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from vmnav.shared import prior as prior_mod
from vmnav.shared.config import load_config
from vmnav.shared.prior import compact_path, load_prior
from vmnav.shared.runs import launch
from vmnav.shared.wiring import graph

POOL = str(Path(__file__).parent / "fixtures" / "pool.toml")


@pytest.fixture(scope="module")
def exploration(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("prior") / "explore-pool-0.mcap"
    cfg = load_config(run={"max_sim_time_s": 40.0}, mission={"world": POOL},
                      control={"pose_source": "slam/pose"})
    launch("explore", graph("explore"), cfg, "inproc", path)
    return path


@pytest.fixture
def recording(exploration, tmp_path) -> Path:
    path = tmp_path / exploration.name
    shutil.copy2(exploration, path)
    prior_mod._load.cache_clear()  # each test reads from disk, not from this process's cache
    yield path
    prior_mod._load.cache_clear()


def _reads_of_the_recording(monkeypatch) -> list[Path]:
    reads: list[Path] = []
    real = prior_mod.iter_envelopes

    def counting(path, *args, **kwargs):
        reads.append(Path(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(prior_mod, "iter_envelopes", counting)
    return reads


def _same(a, b) -> None:
    assert a.graph == b.graph
    assert a.world == b.world and a.world is not None
    assert sorted(a.scans) == sorted(b.scans) and a.scans
    for key, scan in a.scans.items():
        np.testing.assert_array_equal(scan.points_xy, b.scans[key].points_xy)
        assert scan.pose == b.scans[key].pose and scan.stamp_ns == b.scans[key].stamp_ns
    np.testing.assert_array_equal(a.occupancy.occupancy, b.occupancy.occupancy)
    assert a.occupancy.origin_xy == b.occupancy.origin_xy


def test_the_compact_copy_gives_the_recordings_prior_without_reading_it(recording, monkeypatch):
    reads = _reads_of_the_recording(monkeypatch)
    first = load_prior(recording)
    assert reads == [recording] and compact_path(recording).is_file()
    assert compact_path(recording).stat().st_size < recording.stat().st_size / 4
    prior_mod._load.cache_clear()
    second = load_prior(recording)
    assert reads == [recording]  # the second process-like read took the compact copy
    _same(first, second)


def test_a_changed_recording_is_read_again(recording, monkeypatch):
    reads = _reads_of_the_recording(monkeypatch)
    load_prior(recording)
    st = recording.stat()
    os.utime(recording, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # recorded again
    prior_mod._load.cache_clear()
    load_prior(recording)
    assert reads == [recording, recording]
    prior_mod._load.cache_clear()
    load_prior(recording)  # and the copy written afresh serves the next read
    assert len(reads) == 2


def test_a_damaged_compact_copy_falls_back_to_the_recording(recording, monkeypatch):
    good = load_prior(recording)
    data = compact_path(recording).read_bytes()
    compact_path(recording).write_bytes(data[: len(data) // 2])
    reads = _reads_of_the_recording(monkeypatch)
    prior_mod._load.cache_clear()
    _same(good, load_prior(recording))
    assert reads == [recording]
