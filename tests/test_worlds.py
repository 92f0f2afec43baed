"""The three environments, the world file format and its errors, and the world CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Point
from shapely.ops import unary_union

from vmnav.shared.world import WorldError, builtin_worlds, load_world

from .conftest import run_cli

POOL = Path(__file__).parent / "fixtures" / "pool.toml"


def test_the_three_paper_environments_are_built_in():
    assert builtin_worlds() == ["bridge-tunnel", "fish-farm", "marina"]
    sizes = {n: load_world(n).size_m for n in builtin_worlds()}
    assert sizes == {"marina": (300, 200), "fish-farm": (250, 150), "bridge-tunnel": (600, 150)}
    pens = [s for s in load_world("fish-farm").structures if s.kind == "circle"]
    assert len(pens) == 6 and all(p.radius_m == 12.5 for p in pens)  # about 25 m across


@pytest.mark.parametrize("name", ["marina", "fish-farm", "bridge-tunnel"])
def test_every_goal_route_crosses_water_beyond_sonar_range(name):
    world = load_world(name)
    structures = unary_union(world.shapes())
    start = (world.start.x_m, world.start.y_m)
    for goal in world.goals:
        line = LineString([start, goal])
        farthest = max(structures.distance(line.interpolate(f, normalized=True))
                       for f in np.linspace(0, 1, 101))
        assert farthest > 30.0, f"goal {goal} of {name} never leaves sonar range"
        assert structures.distance(Point(goal)) > world.goal_tolerance_m


@pytest.mark.parametrize("name", ["marina", "fish-farm", "bridge-tunnel"])
def test_the_exploration_route_is_safe_and_sees_every_structure(name):
    world = load_world(name)
    route = LineString(world.explore)
    union = unary_union(world.shapes())
    assert union.distance(route) > 5.0  # room for tracking error around a 2.6 m vehicle
    for shape in world.shapes():
        assert shape.distance(route) < 25.0, "every structure comes within sonar range"
    # the route passes some stretch twice, so that SLAM can close loops on its way
    legs = [LineString(world.explore[i:i + 2]) for i in range(len(world.explore) - 1)]
    revisits = sum(1 for i, a in enumerate(legs) for b in legs[i + 2:] if a.distance(b) < 15.0)
    assert revisits >= 2


def _bad_world(tmp_path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(POOL.read_text().replace(*text))
    return path


def test_a_malformed_structure_names_its_field_and_line(tmp_path):
    path = _bad_world(tmp_path, ("radius_m = 1.0", "radius_m = -1.0"))
    with pytest.raises(WorldError) as err:
        load_world(str(path))
    line = next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if "-1.0" in ln)
    assert f"line {line}" in str(err.value)
    assert "structures[2].radius_m" in str(err.value)


def test_a_goal_outside_the_bounds_is_named(tmp_path):
    path = _bad_world(tmp_path, ("[70, 35]", "[700, 35]"))
    with pytest.raises(WorldError, match=r"line 6: .*goals\[1\] \(700.0, 35.0\) lies outside"):
        load_world(str(path))


def test_broken_toml_and_unknown_worlds(tmp_path):
    path = _bad_world(tmp_path, ("kind = \"circle\"", "kind = circle"))
    with pytest.raises(WorldError, match="not valid TOML"):
        load_world(str(path))
    with pytest.raises(WorldError, match="built-in worlds: bridge-tunnel, fish-farm, marina"):
        load_world("atlantis")


def test_worlds_command_lists_start_goals_and_size():
    rows = json.loads(run_cli("worlds", "--json", check=True).stdout)
    marina = next(r for r in rows if r["name"] == "marina")
    assert marina["size_m"] == [300, 200] and len(marina["goals"]) == 3
    assert "bridge-tunnel" in run_cli("worlds", check=True).stdout


def test_drive_and_plot_from_the_command_line(tmp_path):
    record = tmp_path / "pool.mcap"
    proc = run_cli("drive", str(POOL), "--runner", "inproc", "--max-sim-time", "40",
                   "--record", str(record), "--json", timeout=300, check=True)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["env"] == "pool" and summary["distance_m"] > 20
    assert summary["cross_track_mean_m"] < 1.0
    plot = run_cli("plot", str(record), "--out", str(tmp_path / "pool.png"), check=True)
    assert (tmp_path / "pool.png").stat().st_size > 10_000, plot.stderr


def test_drive_errors_are_one_line(tmp_path):
    proc = run_cli("drive", "atlantis")
    assert proc.returncode == 2 and "built-in worlds" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = run_cli("drive", str(POOL), "--pose-source", "gps")
    assert proc.returncode == 2 and "truth or slam" in proc.stderr
    proc = run_cli("plot", str(tmp_path / "missing.mcap"))
    assert proc.returncode == 1 and "no such file" in proc.stderr
