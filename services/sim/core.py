"""The simulator service: integrates the vehicle at a fixed step under the latest thrust and
samples its sensors at their own rates, stamping each sample with its exact simulated time.

inputs:  control/thrust
outputs: clock (every tick), sim/truth (truth_hz), sensors/dvl (dvl rate), sensors/imu (imu rate),
         sensors/sonar (sonar rate)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vmnav.services.sim import vehicle
from vmnav.services.sim.geometry import WorldGeometry
from vmnav.services.sim.sensors import DvlModel, ImuModel
from vmnav.services.sim.sonar import SonarModel
from vmnav.shared import topics
from vmnav.shared.bus import NS_PER_S, Envelope
from vmnav.shared.messages import Clock, DvlSample, ImuSample, Thrust, Truth


class _Rate:
    """Sample times k * 1e9 / rate_hz ns, rounded: exact long-run rates at any step size."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz, self.k = rate_hz, 0

    def due(self, t_ns: int) -> list[int]:
        stamps = []
        while round(self.k * NS_PER_S / self.rate_hz) <= t_ns:
            stamps.append(round(self.k * NS_PER_S / self.rate_hz))
            self.k += 1
        return stamps


@dataclass
class SimModels:
    params: vehicle.VehicleParams
    geometry: WorldGeometry
    dvl: DvlModel
    imu: ImuModel
    sonar: SonarModel
    radius_m: float


class Sim:
    inputs = (topics.THRUST,)
    outputs = (topics.CLOCK, topics.SIM_TRUTH, topics.DVL, topics.IMU, topics.SONAR)

    def __init__(self, name: str, models: SimModels, start_pose: tuple[float, float, float],
                 step_hz: float, rates_hz: dict[str, float]) -> None:
        self.name = name
        self.m = models
        self.state = np.array([*start_pose, 0.0, 0.0, 0.0])
        self.tau = np.zeros(3)
        self.dt_ns = round(NS_PER_S / step_hz)
        self.t_ns = 0
        self.collided = False
        self.rates = {topic: _Rate(hz) for topic, hz in rates_hz.items()}

    def _samples(self, t_ns: int) -> list[Envelope]:
        x, y, psi, u, v, r = self.state
        out = []
        for stamp in self.rates[topics.SIM_TRUTH].due(t_ns):
            out.append(Envelope.wrap(topics.SIM_TRUTH, stamp, Truth(
                x_m=x, y_m=y, yaw_rad=psi, u_mps=u, v_mps=v, r_radps=r, collided=self.collided)))
        for stamp in self.rates[topics.DVL].due(t_ns):
            du, dv = self.m.dvl.sample(np.array([u, v]))
            out.append(Envelope.wrap(topics.DVL, stamp, DvlSample(u_mps=du, v_mps=dv)))
        for stamp in self.rates[topics.IMU].due(t_ns):
            yaw, rate = self.m.imu.sample(psi, r)
            out.append(Envelope.wrap(topics.IMU, stamp, ImuSample(yaw_rad=yaw,
                                                                  yaw_rate_radps=rate)))
        for stamp in self.rates[topics.SONAR].due(t_ns):
            image = self.m.sonar.render(x, y, psi)
            out.append(Envelope.wrap(topics.SONAR, stamp, self.m.sonar.message(image)))
        return out

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:  # the latest thrust holds until the next
            thrust: Thrust = env.decode()
            self.tau = np.array([thrust.surge_n, thrust.sway_n, thrust.yaw_nm])
        out = [Envelope.wrap(topics.CLOCK, t_ns, Clock(t_ns=t_ns))]
        if self.t_ns == 0 and t_ns == 0:
            return out + self._samples(0)
        dt_s = self.dt_ns / NS_PER_S
        while self.t_ns + self.dt_ns <= t_ns:
            if not self.collided:
                self.state = vehicle.step(self.m.params, self.state, self.tau, dt_s)
                if self.m.geometry.collides(self.state[0], self.state[1], self.m.radius_m):
                    self.collided = True
                    self.state[3:] = 0.0  # stopped against the structure
            self.t_ns += self.dt_ns
            out += self._samples(self.t_ns)
        return out
