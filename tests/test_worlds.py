"""The three environments, the world file format and its errors, and the world CLI."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Point
from shapely.ops import unary_union

from vmnav.shared.analysis import recorded_config
from vmnav.shared.config import load_config
from vmnav.shared.recording import read_metadata
from vmnav.shared.tradeoff import TradeoffError, tradeoffs
from vmnav.shared.world import WORLD_RECORD, WorldError, builtin_worlds, load_world

from .conftest import run_cli

POOL = Path(__file__).parent / "fixtures" / "pool.toml"
LOCK = Path(__file__).parent / "fixtures" / "lock-and-dam.toml"  # a world nobody tuned on
README = Path(__file__).parents[1] / "README.md"


BUILTIN = ["bridge-tunnel", "fish-farm", "marina"]
MIN_OPEN_WATER_SHARE = 0.4  # of the shortest path, farther than sonar range from every structure
MAX_FOLLOWING_RATIO = 1.6   # the structure-following route's length over the shortest one's


def test_the_three_paper_environments_are_built_in():
    assert builtin_worlds() == BUILTIN
    for name in BUILTIN:
        width, height = load_world(name).size_m
        assert 300 <= max(width, height) <= 600, name  # large-scale: a few hundred metres
    farm = load_world("fish-farm").structures
    pens = [s for s in farm if s.name.startswith("pen-")]
    assert len(pens) == 6 and all(p.kind == "circle" and p.radius_m == 12.5 for p in pens)
    # what a real farm has around its pens: a feed barge (not round) and a grid of mooring buoys
    assert any(s.name == "feed-barge" and s.kind == "polygon" for s in farm)
    assert sum(s.name.startswith("grid-buoy") for s in farm) >= 12
    trestles = [s for s in load_world("bridge-tunnel").structures if s.name.startswith("trestle")]
    assert len(trestles) >= 2
    for t in trestles:  # bents of several piles across the axis, every 10-20 m
        assert t.piles_per_bent >= 3 and 10.0 <= t.bent_spacing_m <= 20.0
    assert sum(s.name.startswith("island") for s in load_world("bridge-tunnel").structures) == 2


@pytest.fixture(scope="module")
def figures():
    """shared/tradeoff.py's figures for every built-in world, with the run's config."""
    cfg = load_config()
    sonar, clearance = cfg.sim.sonar.range_max_m, cfg.planner.clearance_m
    return {n: tradeoffs(load_world(n), sonar, clearance) for n in BUILTIN}


@pytest.mark.parametrize("name", BUILTIN)
def test_the_world_file_states_its_tradeoff_figures(name, figures):
    stated = load_world(name).tradeoff
    assert stated is not None
    cfg = load_config()
    assert stated.sonar_range_m == cfg.sim.sonar.range_max_m
    assert stated.clearance_m == cfg.planner.clearance_m
    for k, got in enumerate(figures[name]):
        assert got.shortest_m == pytest.approx(stated.shortest_m[k], abs=1.0), (name, k + 1)
        assert got.following_m == pytest.approx(stated.following_m[k], abs=1.0), (name, k + 1)
        assert got.open_water_share == pytest.approx(stated.open_water_share[k], abs=0.01)
        assert got.ratio == pytest.approx(stated.ratio[k], abs=0.01), (name, k + 1)


@pytest.mark.parametrize("name", BUILTIN)
def test_every_goal_is_a_tradeoff(name, figures):
    for k, got in enumerate(figures[name], 1):
        assert got.open_water_share >= MIN_OPEN_WATER_SHARE, (name, k)
        assert 1.1 <= got.ratio <= MAX_FOLLOWING_RATIO, (name, k)


def _poses(route: LineString, step_m: float = 5.0) -> np.ndarray:
    """(N, 4): arc length, x, y, heading of the route every step_m."""
    s = np.arange(0.0, route.length, step_m)
    xy = np.array([route.interpolate(v).coords[0] for v in s])
    ahead = np.array([route.interpolate(min(v + 1.0, route.length)).coords[0] for v in s])
    heading = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
    return np.column_stack([s, xy, heading])


def revisited_share(route: LineString, within_m: float = 15.0, heading_deg: float = 45.0,
                    apart_m: float = 200.0) -> float:
    """The share of the route that passes, before or after, within within_m of itself in a
    heading within heading_deg, at least apart_m of route away: where the forward-looking sonar
    sees the same place from the same side again, so that a loop can close."""
    p = _poses(route)
    near = np.hypot(p[:, None, 1] - p[None, :, 1], p[:, None, 2] - p[None, :, 2]) <= within_m
    turn = np.abs(np.angle(np.exp(1j * (p[:, None, 3] - p[None, :, 3]))))
    far = np.abs(p[:, None, 0] - p[None, :, 0]) >= apart_m
    return float((near & far & (turn <= np.radians(heading_deg))).any(axis=1).mean())


ROUTE_M = {"bridge-tunnel": (1500, 2400), "fish-farm": (1500, 2400), "marina": (1500, 2400),
           str(LOCK): (800, 1200)}


@pytest.mark.parametrize("name", sorted(ROUTE_M))
def test_the_exploration_route_is_safe_sees_everything_and_revisits(name):
    world = load_world(name)
    route = LineString(world.explore)
    lo, hi = ROUTE_M[name]
    assert lo <= route.length <= hi  # at 1 m/s, at most 40 minutes simulated
    union = unary_union(world.shapes())
    assert union.distance(route) >= 6.0  # room for pure pursuit's tracking error
    for s in world.structures:  # each structure comes well within sonar range
        one = world.model_copy(update={"structures": (s,)})
        assert min(shape.distance(route) for shape in one.shapes()) < 25.0, s.name
    clearance = load_config().planner.clearance_m
    for xy in [(world.start.x_m, world.start.y_m), *world.goals]:
        # clear of structures, yet at one: an operator launches from, and goes to, something
        assert clearance + world.goal_tolerance_m < union.distance(Point(xy)) <= 20.0, xy
    first = math.atan2(world.explore[1][1] - world.explore[0][1],
                       world.explore[1][0] - world.explore[0][0])
    assert abs(math.remainder(first - world.start.yaw_rad, math.tau)) < math.radians(30)
    assert world.explore[0] == (world.start.x_m, world.start.y_m)
    # the same places seen again in the same heading all along the route, not only at its end
    assert revisited_share(route) >= 0.8


def test_revisits_count_only_in_a_similar_heading():
    out_and_back = LineString([(0, 0), (400, 0), (400, 10), (0, 10)])
    assert revisited_share(out_and_back) == 0.0  # passes 10 m apart, but heading the other way
    twice = LineString([(0, 0), (400, 0), (400, 60), (0, 60), (0, 5), (400, 5)])
    assert 0.6 < revisited_share(twice) < 0.8


BAY = """name = "bay"
bounds_m = [0, 0, 300, 300]
start = {{ x_m = {x}, y_m = {y}, yaw_deg = 0 }}
goals = [[200, 10], [100, 10], [10, 100]]
explore = [[10, 200], [10, 100]]

[[structures]]
name = "shore"
kind = "polygon"
points = [[0, 0], [300, 0], [300, 3], [3, 3], [3, 300], [0, 300]]
"""


def test_tradeoff_of_a_goal_across_an_open_bay(tmp_path):
    """A right-angled shore: the shortest path crosses the bay, the following route keeps within
    30 m of the shore and cuts the corner inside that band."""
    path = tmp_path / "bay.toml"
    path.write_text(BAY.format(x=10, y=200))
    got = tradeoffs(load_world(str(path)), 30.0, 3.0)
    assert got[0].shortest_m == pytest.approx(math.dist((10, 200), (200, 10)), rel=0.02)
    # open water where farther than 30 m from both shores: from x = 33 to x = 177 of 10..200
    assert got[0].open_water_share == pytest.approx((177 - 33) / 190, abs=0.03)
    # the band's inner corner is (33, 33): 10,200 -> 33,33 -> 200,10 is the shortest in it
    corner = math.dist((10, 200), (33, 33)) + math.dist((33, 33), (200, 10))
    assert got[0].following_m == pytest.approx(corner, rel=0.03)  # grid paths: up to ~3 % longer
    assert got[2].open_water_share == 0.0 and got[2].ratio == pytest.approx(1.0, abs=0.01)
    assert [len(g.shortest_path) > 2 for g in got] == [True] * 3


def test_tradeoff_refuses_a_start_out_of_sonar_range(tmp_path):
    path = tmp_path / "bay.toml"
    path.write_text(BAY.format(x=100, y=100))
    with pytest.raises(TradeoffError, match=r"start \(100.0, 100.0\) lies out of sonar range"):
        tradeoffs(load_world(str(path)), 30.0, 3.0)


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


def test_a_top_level_key_below_a_table_is_said_to_belong_at_the_top_level(tmp_path):
    text = POOL.read_text()
    path = tmp_path / "late.toml"
    path.write_text(text.replace("goal_tolerance_m = 2.0\n", "") + "goal_tolerance_m = 2.0\n")
    with pytest.raises(WorldError) as err:
        load_world(str(path))
    last = len(path.read_text().splitlines())
    assert f"line {last}: structures[2].goal_tolerance_m: goal_tolerance_m belongs at the top " \
        "level" in str(err.value)
    path.write_text(text.replace("[[structures]]", "[tradeoff]\nexplore = [[1, 1], [2, 2]]\n\n"
                                 "[[structures]]", 1))
    with pytest.raises(WorldError, match=r"line 11: tradeoff.explore: explore belongs at the top"):
        load_world(str(path))


def test_a_tradeoff_table_that_contradicts_itself_is_named(tmp_path):
    path = tmp_path / "t.toml"
    table = ("[tradeoff]\nsonar_range_m = 30\nclearance_m = 3\nshortest_m = [100, 100, 100]\n"
             "open_water_share = [0.5, 0.5, 0.5]\nfollowing_m = [120, 130, 140]\n"
             "ratio = [1.2, 1.3, 1.5]\n\n")
    path.write_text(POOL.read_text().replace("[[structures]]", table + "[[structures]]", 1))
    line = path.read_text().splitlines().index("ratio = [1.2, 1.3, 1.5]") + 1
    with pytest.raises(WorldError, match=rf"line {line}: tradeoff: ratio\[2\] must be following_m"):
        load_world(str(path))


def test_the_readme_example_loads_and_states_its_own_figures(tmp_path):
    text = README.read_text()
    section = text[text.index("### The world file format"):]
    example = section[section.index("```toml\n") + 8:section.index("```\n", 10)]
    path = tmp_path / "my-harbour.toml"
    path.write_text(example)
    world = load_world(str(path))
    assert {s.kind for s in world.structures} == {"polygon", "circle", "piles", "bents"}
    stated = world.tradeoff
    got = tradeoffs(world, stated.sonar_range_m, stated.clearance_m)
    assert [round(g.shortest_m, 1) for g in got] == pytest.approx(stated.shortest_m, abs=0.2)
    assert [round(g.following_m, 1) for g in got] == pytest.approx(stated.following_m, abs=0.2)
    assert [g.open_water_share for g in got] == pytest.approx(stated.open_water_share, abs=0.01)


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
    assert marina["size_m"] == list(load_world("marina").size_m) and len(marina["goals"]) == 3
    assert marina["tradeoff"]["ratio"] == list(load_world("marina").tradeoff.ratio)
    assert marina["explore_m"] == pytest.approx(LineString(load_world("marina").explore).length,
                                                abs=0.1)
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


def test_a_recording_carries_its_world_file_and_reads_where_the_file_is_not(tmp_path,
                                                                            monkeypatch):
    # a drive on a world file of one's own, named relative to where it ran; then the file
    # changes (a structure moved) and the recording goes elsewhere: read, re-run and drawn,
    # it is the recorded world that counts
    made, later = tmp_path / "made", tmp_path / "later"
    made.mkdir()
    later.mkdir()
    text = POOL.read_text()
    (made / "pool.toml").write_text(text)
    run_cli("drive", "pool.toml", "--runner", "inproc", "--max-sim-time", "15",
            "--record", "d.mcap", cwd=made, timeout=300, check=True)
    record = later / "d.mcap"
    shutil.move(made / "d.mcap", record)
    meta = read_metadata(record)  # the world as the command named it, and its text
    assert meta[WORLD_RECORD] == {"given": "pool.toml", "toml": text}
    moved = text.replace("[[0, 45], [80, 45], [80, 50], [0, 50]]",
                         "[[0, 40], [80, 40], [80, 50], [0, 50]]")
    assert moved != text
    (made / "pool.toml").write_text(moved)  # what the recording's config names, now changed
    monkeypatch.chdir(made)
    assert load_world("pool.toml").structures[0].points[0] == (0.0, 40.0)
    world = load_world(recorded_config(record).mission.world)
    assert world.structures[0].points[0] == (0.0, 45.0)
    rerun = run_cli("rerun", str(record), "control", "--expect-identical", cwd=made,
                    timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    (made / "pool.toml").unlink()
    plot = run_cli("plot", "d.mcap", "--out", "d.png", cwd=later, check=True)
    assert (later / "d.png").stat().st_size > 10_000, plot.stderr
