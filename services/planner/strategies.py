"""How a replan chooses among its candidate paths: one small interface, strategies by name.

- `vm`: the paper's virtual-map utility, U = - sum log det Sigma_v - alpha * length; argmax.
- `vm-rel`: the same, each crossed cell counted relative to the map's best cell (utility.py),
  so that length is never a reward.
- `vm-heading`: the paper's utility with a virtual map per heading sector (heading.py): a cell
  counts only what keyframes of about the heading the path crosses it in saw, the views a loop
  closure can match. `vm-heading-rel`: the same maps, each cell counted relative to their best
  cell, as `vm-rel` counts them.
- `vm-rel-search`, `vm-heading-rel-search`: `vm-rel` and `vm-heading-rel` with one more
  candidate, the roadmap path that maximises their utility (search.py).
- `sd`: shortest distance: only the shortest-distance actions, U = - length.
- `em`: full belief propagation along every candidate (em.py), U = - sum over the map of
  log det Sigma_v' - alpha * length.

Another strategy comes from an installed package: an entry point in the `vmnav.strategies` group
(shared/plugins.py) names a factory called with the run's `VmnavConfig`; `--planner NAME` picks it.

Every strategy reports its terms (uncertainty, length) for its candidates; `sd` reports what the
virtual map would have said of its path, so a recording shows that too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from vmnav.services.planner.utility import CostMap, Terms, utility
from vmnav.shared import topics
from vmnav.shared.errors import ConfigError
from vmnav.shared.geometry import polyline_length
from vmnav.shared.messages import OccupancyGrid, PoseGraph

if TYPE_CHECKING:
    from vmnav.services.planner.em import EmParams
    from vmnav.services.planner.heading import HeadingParams
    from vmnav.services.planner.search import SegmentCosts
    from vmnav.shared.config import VmnavConfig


@dataclass(frozen=True)
class Scored:
    terms: Terms
    utility: float


@dataclass(frozen=True)
class Beliefs:
    """What a strategy may read at a replan: the latest of each planner input."""

    costmap: CostMap | None = None
    graph: PoseGraph | None = None
    occupancy: OccupancyGrid | None = None
    bounds_m: tuple[float, float, float, float] | None = None  # the planner's map bounds


class Searchable(Protocol):
    """A strategy whose utility is minus alpha * length minus a sum of non-negative segment
    costs: the planner offers it the roadmap path that maximises it (search.py)."""

    alpha_per_m: float

    def segment_costs(self, beliefs: Beliefs) -> tuple[object, SegmentCosts]:
        """(a key that changes when the costs do, the costs of segments (starts, ends))."""
        ...


def searchable(strategy: object) -> Searchable | None:
    """The strategy as a `Searchable` when it asks for the search (`searches`), else None."""
    return strategy if getattr(strategy, "searches", False) else None  # type: ignore[return-value]


class Strategy(Protocol):
    name: str
    requires: tuple[str, ...]  # topics it cannot plan without (beyond pose, occupancy, goal)
    uses_revisits: bool  # whether place-revisiting candidates are generated for it

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]: ...


@dataclass(frozen=True)
class VirtualMapStrategy:
    alpha_per_m: float
    step_m: float
    relative: bool = False  # vm-rel
    search: bool = False  # vm-rel-search (relative only): the search's candidate, padded map
    uses_revisits: bool = True
    requires: tuple[str, ...] = (topics.VIRTUAL_MAP,)
    # search: the padded map of the last virtual map given, (that map, its padded copy)
    _padded: list[tuple[CostMap, CostMap]] = field(default_factory=list, compare=False,
                                                    repr=False)

    def __post_init__(self) -> None:
        if self.search and not self.relative:
            raise ConfigError("the utility search needs relative costs (vm-rel-search)")

    @property
    def name(self) -> str:
        return "vm-rel-search" if self.search else "vm-rel" if self.relative else "vm"

    @property
    def searches(self) -> bool:
        return self.search

    def _costmap(self, beliefs: Beliefs) -> CostMap:
        assert beliefs.costmap is not None
        if not self.search or beliefs.bounds_m is None:
            return beliefs.costmap
        if not self._padded or self._padded[0][0] is not beliefs.costmap:
            self._padded[:] = [(beliefs.costmap, beliefs.costmap.padded(beliefs.bounds_m))]
        return self._padded[0][1]

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]:
        terms = self._costmap(beliefs).terms_of(paths, self.step_m, self.relative)
        return [Scored(t, utility(t, self.alpha_per_m)) for t in terms]

    def segment_costs(self, beliefs: Beliefs) -> tuple[object, SegmentCosts]:
        costmap = self._costmap(beliefs)

        def costs(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
            return segment_uncertainty(costmap.terms_of, starts, ends, self.step_m)

        return costmap, costs


def segment_uncertainty(terms_of: Callable[..., list[Terms]], starts: np.ndarray,
                        ends: np.ndarray, step_m: float) -> np.ndarray:
    """The relative uncertainty term of each segment (starts[i] to ends[i]) alone."""
    if not len(starts):
        return np.zeros(0)
    paths = list(np.stack([np.asarray(starts, dtype=float), np.asarray(ends, dtype=float)], 1))
    return np.array([t.uncertainty for t in terms_of(paths, step_m, True)])


@dataclass(frozen=True)
class ShortestDistanceStrategy:
    step_m: float
    name: str = "sd"
    requires: tuple[str, ...] = ()
    uses_revisits: bool = False

    def score(self, paths: Sequence[np.ndarray], beliefs: Beliefs) -> list[Scored]:
        if beliefs.costmap is not None:
            terms = beliefs.costmap.terms_of(paths, self.step_m)
        else:
            terms = [Terms(0.0, polyline_length(p), 0) for p in paths]
        return [Scored(t, -t.length_m) for t in terms]


STRATEGIES = ("vm", "vm-rel", "vm-heading", "vm-heading-rel", "vm-rel-search",
              "vm-heading-rel-search", "sd", "em")
# they take HeadingParams
HEADING_STRATEGIES = ("vm-heading", "vm-heading-rel", "vm-heading-rel-search")


def known_strategies() -> tuple[str, ...]:
    """The built-in strategies, then those installed packages declare (`vmnav.strategies`)."""
    from vmnav.shared.plugins import STRATEGIES_GROUP, installed

    return STRATEGIES + tuple(sorted(n for n in installed(STRATEGIES_GROUP)
                                     if n not in STRATEGIES))


def plugin_strategy(name: str, config: VmnavConfig) -> Strategy:
    """An installed strategy: its `vmnav.strategies` entry point called with the run's config."""
    from vmnav.shared.plugins import STRATEGIES_GROUP, installed, load

    if name not in installed(STRATEGIES_GROUP):
        raise ConfigError(f"unknown planner strategy {name!r}; use one of "
                          f"{', '.join(known_strategies())}")
    strategy = load(name, STRATEGIES_GROUP, f"planner strategy {name!r}").factory(config)
    missing = [a for a in ("name", "requires", "uses_revisits", "score")
               if not hasattr(strategy, a)]
    if missing:
        raise ConfigError(f"planner strategy {name!r} returned {type(strategy).__name__}, "
                          f"which lacks {', '.join(missing)} (the Strategy interface)")
    return strategy


def make_strategy(name: str, alpha_per_m: float, step_m: float,
                  em: EmParams | None = None, heading: HeadingParams | None = None) -> Strategy:
    if name in ("vm", "vm-rel", "vm-rel-search"):
        return VirtualMapStrategy(alpha_per_m, step_m, relative=name != "vm",
                                  search=name == "vm-rel-search")
    if name in HEADING_STRATEGIES:
        if heading is None:
            raise ConfigError(f"planner strategy {name!r} needs its parameters "
                              "(HeadingParams)")
        from vmnav.services.planner.heading import HeadingVirtualMapStrategy

        return HeadingVirtualMapStrategy(heading, relative=name != "vm-heading",
                                         search=name == "vm-heading-rel-search")
    if name == "sd":
        return ShortestDistanceStrategy(step_m)
    if name == "em":
        if em is None:
            raise ConfigError("planner strategy 'em' needs its parameters (EmParams)")
        from vmnav.services.planner.em import EmStrategy

        return EmStrategy(em)
    raise ConfigError(f"unknown planner strategy {name!r}; use one of "
                      f"{', '.join(known_strategies())}")


def choose(scored: Sequence[Scored]) -> int:
    """Index of the highest utility; the first of equals (the shortest-distance action leads)."""
    return int(np.argmax([s.utility for s in scored]))
