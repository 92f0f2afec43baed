"""Environments: the structures of a world, its start, its numbered goals and its exploration route.

A world is a TOML file (the built-in ones are in `shared/worlds/`; a user's is any path); the
README's "The world file format" has a complete example. Top-level keys: `name`, `description`,
`bounds_m`, `start`, `goals`, `goal_tolerance_m`, `explore`; an optional `[tradeoff]` table (the
figures `shared/tradeoff.py` computes, stated per goal); one `[[structures]]` table per structure,
of kind `polygon` (points), `circle` (center, radius_m), `piles` (a straight row: start, end,
spacing_m, radius_m) or `bents` (a trestle: a row of piles across a polyline axis every
bent_spacing_m). Coordinates are `map` (ENU) metres; yaw is counter-clockwise from +x, degrees.

A file that does not parse, or whose values are wrong, gets a `WorldError` that names the file,
the line and the field; a top-level key written below a table is said to belong at the top level.
"""

from __future__ import annotations

import math
import re
import tomllib
from functools import cache
from itertools import pairwise
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from vmnav.shared.config import MissionConfig
from vmnav.shared.errors import ConfigError, VmnavError
from vmnav.shared.geometry import arc_lengths, segment_lengths

WORLDS_DIR = Path(__file__).with_name("worlds")

XY = tuple[float, float]


class WorldError(VmnavError):
    """A world file is missing or malformed."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose2(_Model):
    x_m: float
    y_m: float
    yaw_deg: float = 0.0

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


class Polygon(_Model):
    kind: Literal["polygon"]
    name: str = ""
    points: tuple[XY, ...] = Field(min_length=3)


class Circle(_Model):
    kind: Literal["circle"]
    name: str = ""
    center: XY
    radius_m: float = Field(gt=0)


class Piles(_Model):
    kind: Literal["piles"]
    name: str = ""
    start: XY
    end: XY
    spacing_m: float = Field(gt=0)
    radius_m: float = Field(gt=0)

    def centers(self) -> list[XY]:
        length = math.dist(self.start, self.end)
        n = int(length // self.spacing_m) + 1
        return [
            (self.start[0] + (self.end[0] - self.start[0]) * i * self.spacing_m / max(length, 1e-9),
             self.start[1] + (self.end[1] - self.start[1]) * i * self.spacing_m / max(length, 1e-9))
            for i in range(n)
        ]


class Bents(_Model):
    """A trestle: along the polyline `path` (its axis), a bent every `bent_spacing_m` of arc
    length from the first point; a bent is a row of `piles_per_bent` piles across the axis,
    `pile_spacing_m` apart and centred on it."""

    kind: Literal["bents"]
    name: str = ""
    path: tuple[XY, ...] = Field(min_length=2)
    bent_spacing_m: float = Field(gt=0)
    piles_per_bent: int = Field(ge=1)
    pile_spacing_m: float = Field(gt=0)
    radius_m: float = Field(gt=0)

    def centers(self) -> list[XY]:
        pts = np.asarray(self.path, dtype=float)
        seg = np.diff(pts, axis=0)
        seg_len, cum = segment_lengths(pts), arc_lengths(pts)
        offsets = (np.arange(self.piles_per_bent) - (self.piles_per_bent - 1) / 2) \
            * self.pile_spacing_m
        out: list[XY] = []
        for s in np.arange(0.0, cum[-1] + 1e-6, self.bent_spacing_m):
            i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg_len) - 1)
            if seg_len[i] == 0:
                continue
            u = seg[i] / seg_len[i]
            x, y = pts[i] + u * (s - cum[i])
            out += [(float(x - o * u[1]), float(y + o * u[0])) for o in offsets]
        return out


Structure = Annotated[Polygon | Circle | Piles | Bents, Field(discriminator="kind")]


class Tradeoff(_Model):
    """What `shared/tradeoff.py` computes for each goal (lists of three, goal 1 first), with the
    sonar range and clearance it used; tests/test_worlds.py recomputes them."""

    sonar_range_m: float = Field(gt=0)
    clearance_m: float = Field(ge=0)
    shortest_m: tuple[float, float, float]
    open_water_share: tuple[float, float, float]
    following_m: tuple[float, float, float]
    ratio: tuple[float, float, float]

    @model_validator(mode="after")
    def _consistent(self) -> Tradeoff:
        for i in range(3):
            if not 0.0 <= self.open_water_share[i] <= 1.0:
                raise ValueError(f"open_water_share[{i}] must lie in [0, 1]")
            if self.shortest_m[i] <= 0 or self.following_m[i] < self.shortest_m[i]:
                raise ValueError(f"following_m[{i}] must be at least shortest_m[{i}] > 0")
            if abs(self.ratio[i] - self.following_m[i] / self.shortest_m[i]) > 0.01:
                raise ValueError(f"ratio[{i}] must be following_m[{i}] / shortest_m[{i}]")
        return self


class World(_Model):
    name: str
    description: str = ""
    bounds_m: tuple[float, float, float, float]
    start: Pose2
    goals: tuple[XY, XY, XY]
    goal_tolerance_m: float = Field(3.0, gt=0)
    explore: tuple[XY, ...] = Field(min_length=2)
    structures: tuple[Structure, ...] = Field(min_length=1)
    tradeoff: Tradeoff | None = None

    @model_validator(mode="after")
    def _inside_bounds(self) -> World:
        x0, y0, x1, y1 = self.bounds_m
        if not (x1 > x0 and y1 > y0):
            raise ValueError("bounds_m must be [x_min, y_min, x_max, y_max] with max > min")
        named = [("start", (self.start.x_m, self.start.y_m))]
        named += [(f"goals[{i}]", g) for i, g in enumerate(self.goals)]
        named += [(f"explore[{i}]", p) for i, p in enumerate(self.explore)]
        for what, (x, y) in named:
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise ValueError(f"{what} ({x}, {y}) lies outside bounds_m {list(self.bounds_m)}")
        return self

    @property
    def explore_length_m(self) -> float:
        return float(sum(math.dist(a, b) for a, b in pairwise(self.explore)))

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.bounds_m[2] - self.bounds_m[0], self.bounds_m[3] - self.bounds_m[1])

    def shapes(self) -> list[Any]:
        """Every structure as a shapely polygon (circles and piles as 64-gons)."""
        from shapely.geometry import Point
        from shapely.geometry import Polygon as ShapelyPolygon

        out: list[Any] = []
        for s in self.structures:
            if isinstance(s, Polygon):
                out.append(ShapelyPolygon(s.points))
            elif isinstance(s, Circle):
                out.append(Point(s.center).buffer(s.radius_m, 16))
            else:
                out += [Point(c).buffer(s.radius_m, 16) for c in s.centers()]
        return out

    def goal(self, number: int) -> XY:
        """Goal 1, 2 or 3."""
        if number not in (1, 2, 3):
            raise WorldError(f"world {self.name} has goals 1, 2 and 3, not {number}")
        return self.goals[number - 1]


def route_of(world: World, mission: MissionConfig) -> np.ndarray:
    """The polyline guidance follows in a run. 'explore': the world's exploration route;
    'goalN': straight from the start to goal N; 'planner': stay at the start until planner/path
    says where to go (to mission.goal, or to each of mission.goals in turn)."""
    start = (world.start.x_m, world.start.y_m)
    if mission.route == "planner":
        if mission.goal not in (1, 2, 3) and not mission.goals:
            raise ConfigError("mission.route 'planner' needs mission.goal 1, 2 or 3")
        return np.array([start], dtype=float)
    if mission.route == "explore":
        return np.array(world.explore, dtype=float)
    if mission.route in ("goal1", "goal2", "goal3"):
        return np.array([start, world.goal(int(mission.route[-1]))], dtype=float)
    raise ConfigError(
        f"mission.route {mission.route!r}: use 'explore', 'goal1', 'goal2', 'goal3' or 'planner'"
    )


def builtin_worlds() -> list[str]:
    return sorted(p.stem for p in WORLDS_DIR.glob("*.toml"))


def world_path(name_or_path: str) -> Path:
    """The file of a built-in world by name (`marina`), or a world file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = WORLDS_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise WorldError(f"unknown world {name_or_path!r}; built-in worlds: "
                             f"{', '.join(builtin_worlds())} (or give a .toml file)")
    if not path.is_file():
        raise WorldError(f"world file {path} does not exist")
    return path


# A run's recording carries its world (`WORLD_RECORD` metadata: the value the config names and
# the file's text), so that a recording made on a world file of one's own re-runs, replans and
# draws where that file is not, or has changed since.
WORLD_RECORD = "vmnav.world"


def world_record(name_or_path: str) -> dict[str, str]:
    """The metadata record of the world `name_or_path` names: the value as given and the text."""
    return {"given": name_or_path, "toml": world_path(name_or_path).read_text()}


def recorded_world(given: str, record: dict[str, str] | None) -> str:
    """A value for `mission.world` that loads the world a recording was made on: `given` (the
    recorded config's) while it still leads to the recorded text; else a copy of that text
    in this user's cache (`<tmp>/vmnav-worlds-<uid>/<digest>/<the file's name>`). A recording
    without the record (older than it) keeps `given`."""
    import hashlib
    import os
    import tempfile

    if not record or "toml" not in record:
        return given
    text = record["toml"]
    try:
        if world_path(given).read_text() == text:
            return given
    except (WorldError, OSError):
        pass
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    name = Path(given).name if Path(given).suffix == ".toml" else f"{given}.toml"
    copy = Path(tempfile.gettempdir()) / f"vmnav-worlds-{os.getuid()}" / digest / name
    if not (copy.is_file() and copy.read_text() == text):
        copy.parent.mkdir(parents=True, exist_ok=True)
        tmp = copy.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(copy)  # whole or not at all, for processes reading it at once
    return str(copy)


def load_world(name_or_path: str) -> World:
    """A built-in world by name (`marina`), or a world file by path (read again once the file
    has changed, and a relative path as it leads from the working directory of the moment)."""
    path = world_path(name_or_path)
    return _load_world_file(str(path.resolve()), path.stat().st_mtime_ns, str(path))


@cache
def _load_world_file(resolved: str, mtime_ns: int, shown: str) -> World:
    """The world in file `resolved` (as it was at `mtime_ns`), named `shown` in errors."""
    path = Path(shown)
    text = Path(resolved).read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{path}: not valid TOML: {exc}") from None
    try:
        return World.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # a top-level key written below a table explains the table's other errors: say that first
        err = next((e for e in errors if e["type"] == "extra_forbidden" and len(e["loc"]) >= 2
                    and e["loc"][-1] in World.model_fields), errors[0])
        loc = [p for p in err["loc"] if p not in ("polygon", "circle", "piles", "bents")]
        field = ".".join(str(p) if isinstance(p, str) else f"[{p}]" for p in loc)
        field = field.replace(".[", "[")
        msg = err["msg"].removeprefix("Value error, ")
        named = re.match(r"[a-z_]+", msg) if err["type"] == "value_error" else None
        if not loc:  # a whole-world check: its message starts with the field it is about
            loc = [named.group(0)] if named else []
        elif named and len(loc) == 1:  # a whole-table check, likewise
            loc = [*loc, named.group(0)]
        elif err["type"] == "extra_forbidden" and len(loc) >= 2 and loc[-1] in World.model_fields:
            table = "[[structures]]" if loc[0] == "structures" else f"[{loc[0]}]"
            msg = (f"{loc[-1]} belongs at the top level, above the first table: below a {table} "
                   "header, TOML reads it as part of that table")
        line = _line_of(text, loc)
        where = f"{path} line {line}" if line else str(path)
        raise WorldError(f"{where}: {field + ': ' if field else ''}{msg}") from None


def _line_of(text: str, loc: list[object]) -> int | None:
    """The line a validation error points at: within the k-th `[[structures]]` table for
    structures[k] (or a `[name]` table for name.key), the line that sets the key, else the table's
    header; else the line that sets the top-level key."""
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    headers = [i for i, ln in enumerate(lines) if re.fullmatch(r"\[\[?[A-Za-z_]+\]\]?", ln)]
    span = None
    if len(loc) >= 2 and loc[0] == "structures" and isinstance(loc[1], int):
        mine = [i for i in headers if lines[i] == "[[structures]]"]
        if loc[1] < len(mine):
            span, key = mine[loc[1]], loc[2] if len(loc) >= 3 else None
    elif len(loc) >= 2 and f"[{loc[0]}]" in lines:
        span, key = lines.index(f"[{loc[0]}]"), loc[1]
    if span is not None:
        end = next((i for i in headers if i > span), len(lines))
        for i in range(span + 1, end):
            if key is not None and re.match(rf"{re.escape(str(key))}\s*=", lines[i]):
                return i + 1
        return span + 1
    if loc:
        top = headers[0] if headers else len(lines)
        for i in range(top):
            if re.match(rf"{re.escape(str(loc[0]))}\s*=", lines[i]):
                return i + 1
    return None
