"""A diagnostic SLAM that knows where it is: the SLAM service (core.py) with, at every keyframe,
a fix of the true pose from `sim/truth` with the start's noise (`slam.prior_sigmas`, 0.1 m and
0.01 rad by default). Everything else is the real service's: dead reckoning, sequential ICP, loop
closure, the occupancy map, the marginals.

It is what a perfect exploration would leave as a prior, for one question only: what a planner
could make of a well-localised prior. It is never a default and never runs in a mission unless
named. Explore with it (the exploration alone; the mission's SLAM stays the real one):

    vmnav explore marina --runner inproc --swap slam=vmnav.services.slam.oracle:make
    vmnav experiment run OUT --explore-config truth-fixed.toml   # [services] slam = "..."

inputs: the SLAM service's, and `sim/truth`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from vmnav.services.slam import service
from vmnav.services.slam.core import Keyframe, Slam, _cov9
from vmnav.shared import topics
from vmnav.shared.bus import Envelope
from vmnav.shared.messages import Factor
from vmnav.shared.wiring import RunContext

# truth samples kept to look a keyframe's stamp up in (50 Hz: some seconds of them)
_KEPT = 512


class TruthFixedSlam(Slam):
    inputs = (*Slam.inputs, topics.SIM_TRUTH)

    def __init__(self, *args: object, sigmas: Sequence[float], **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._fix_cov = _cov9(np.diag(np.square(np.asarray(sigmas, dtype=float))))
        self._truth: deque[tuple[int, tuple[float, float, float]]] = deque(maxlen=_KEPT)

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        rest = []
        for env in inbox:
            if env.topic == topics.SIM_TRUTH:
                m = env.decode()
                self._truth.append((env.stamp_ns, (m.x_m, m.y_m, m.yaw_rad)))
            else:
                rest.append(env)
        return super().step(t_ns, rest)

    def _truth_at(self, stamp_ns: int) -> tuple[float, float, float]:
        """The last true pose at or before `stamp_ns` (the sensor sample that made the
        keyframe comes with the truth samples of its tick)."""
        before = [pose for stamp, pose in self._truth if stamp <= stamp_ns]
        if not before:
            raise RuntimeError(f"no sim/truth sample at or before {stamp_ns} ns: the truth-fixed "
                               "SLAM needs sim/truth with the sensors")
        return before[-1]

    def _absolute_factors(self, kf: Keyframe) -> list[Factor]:
        fix = Factor(kind="prior", keys=(kf.key,), measurement=self._truth_at(kf.stamp_ns),
                     covariance=self._fix_cov)
        return [*super()._absolute_factors(kf), fix]


def make(name: str, ctx: RunContext) -> Slam:
    """The SLAM service as services/slam/service.py builds it, with a truth fix per keyframe."""
    return service.build(name, ctx, TruthFixedSlam, sigmas=ctx.config.slam.prior_sigmas)
