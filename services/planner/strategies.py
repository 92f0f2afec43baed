"""How a replan chooses among its candidate paths: one small interface, strategies by name.

- `vm`: the paper's virtual-map utility, U = - sum log det Sigma_v - alpha * length; argmax.
- `sd`: shortest distance: only the shortest-distance actions, U = - length.
- `em`: full EM belief propagation over the same candidates; not written yet (the next wave).

Every strategy reports the same terms (virtual-map uncertainty, length) for its candidates, so a
recording shows what the virtual map would have said of an `sd` path too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vmnav.services.planner.utility import CostMap, Terms, utility
from vmnav.shared.errors import ConfigError


@dataclass(frozen=True)
class Scored:
    terms: Terms
    utility: float


class Strategy(Protocol):
    name: str
    needs_virtual_map: bool
    uses_revisits: bool  # whether place-revisiting candidates are generated for it

    def score(self, paths: Sequence[np.ndarray], costmap: CostMap | None) -> list[Scored]: ...


def _terms(path: np.ndarray, costmap: CostMap | None, step_m: float) -> Terms:
    if costmap is not None:
        return costmap.terms(path, step_m)
    length = float(np.hypot(*np.diff(np.asarray(path, dtype=float), axis=0).T).sum())
    return Terms(0.0, length, 0)


@dataclass(frozen=True)
class VirtualMapStrategy:
    alpha_per_m: float
    step_m: float
    name: str = "vm"
    needs_virtual_map: bool = True
    uses_revisits: bool = True

    def score(self, paths: Sequence[np.ndarray], costmap: CostMap | None) -> list[Scored]:
        assert costmap is not None
        out = []
        for p in paths:
            t = costmap.terms(p, self.step_m)
            out.append(Scored(t, utility(t, self.alpha_per_m)))
        return out


@dataclass(frozen=True)
class ShortestDistanceStrategy:
    step_m: float
    name: str = "sd"
    needs_virtual_map: bool = False
    uses_revisits: bool = False

    def score(self, paths: Sequence[np.ndarray], costmap: CostMap | None) -> list[Scored]:
        out = []
        for p in paths:
            t = _terms(p, costmap, self.step_m)
            out.append(Scored(t, -t.length_m))
        return out


STRATEGIES = ("vm", "sd")


def make_strategy(name: str, alpha_per_m: float, step_m: float) -> Strategy:
    if name == "vm":
        return VirtualMapStrategy(alpha_per_m, step_m)
    if name == "sd":
        return ShortestDistanceStrategy(step_m)
    if name == "em":
        raise ConfigError("planner strategy 'em' (full belief propagation) is not written yet; "
                          "use vm or sd")
    raise ConfigError(f"unknown planner strategy {name!r}; use one of {', '.join(STRATEGIES)}")


def choose(scored: Sequence[Scored]) -> int:
    """Index of the highest utility; the first of equals (the shortest-distance action leads)."""
    return int(np.argmax([s.utility for s in scored]))
