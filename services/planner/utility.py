"""Utility of a candidate path on the virtual map (paper Eq. 7):

    U(X) = - sum over the virtual-map cells X crosses of log det Sigma_v  -  alpha * length(X)

A path crosses a cell when one of its samples (every `step_m`) falls in it; each cell counts once
per path. Cells outside the virtual map are not counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vmnav.services.planner.roadmap import polyline_samples
from vmnav.shared.messages import VirtualMap


@dataclass(frozen=True)
class Terms:
    uncertainty: float  # sum of log det over the crossed cells
    length_m: float
    cells: int


class CostMap:
    """The virtual map's log det per cell, flattened once for fast lookups."""

    def __init__(self, vmap: VirtualMap) -> None:
        self.origin = np.asarray(vmap.origin_xy, dtype=float)
        self.res = float(vmap.resolution_m)
        self.shape = np.shape(vmap.cov_xx)
        self.logdet = np.asarray(vmap.logdet, dtype=float).reshape(-1)

    def crossed_cells(self, path: np.ndarray, step_m: float) -> np.ndarray:
        pts = polyline_samples(path, step_m)
        ij = np.floor((pts - self.origin) / self.res).astype(np.int64)
        rows, cols = self.shape
        inside = (ij[:, 1] >= 0) & (ij[:, 1] < rows) & (ij[:, 0] >= 0) & (ij[:, 0] < cols)
        return np.unique(ij[inside, 1] * cols + ij[inside, 0])

    def terms(self, path: np.ndarray, step_m: float) -> Terms:
        cells = self.crossed_cells(path, step_m)
        length = float(np.hypot(*np.diff(np.asarray(path, dtype=float), axis=0).T).sum())
        return Terms(float(self.logdet[cells].sum()), length, len(cells))


def utility(terms: Terms, alpha_per_m: float) -> float:
    return -terms.uncertainty - alpha_per_m * terms.length_m
