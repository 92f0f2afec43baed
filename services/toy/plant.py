"""Toy plant: a 2-D point mass with linear damping, the clock master of toy runs.

    m * dv/dt = F - c * v,   dx/dt = v        (explicit Euler at `sample_hz`)

Publishes `clock` every tick, and `sim/truth` and a noisy `sensors/dvl` at every sample.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vmnav.shared import topics
from vmnav.shared.bus import NS_PER_S, Envelope
from vmnav.shared.config import ToyConfig
from vmnav.shared.messages import Clock, DvlSample, Thrust, Truth
from vmnav.shared.rng import rng_for
from vmnav.shared.wiring import RunContext


class ToyPlant:
    inputs = (topics.THRUST,)
    outputs = (topics.CLOCK, topics.SIM_TRUTH, topics.DVL)

    def __init__(self, name: str, cfg: ToyConfig, rng: np.random.Generator) -> None:
        self.name = name
        self.mass, self.damping = cfg.mass_kg, cfg.damping_ns_per_m
        self.noise = cfg.velocity_noise_mps
        self.dt_ns = round(NS_PER_S / cfg.sample_hz)
        self.rng = rng
        self.pos = np.zeros(2)
        self.vel = np.zeros(2)
        self.force = np.zeros(2)
        self.t_ns = 0
        self.started = False

    def _samples(self, stamp_ns: int) -> list[Envelope]:
        truth = Truth(x_m=self.pos[0], y_m=self.pos[1], yaw_rad=0.0,
                      u_mps=self.vel[0], v_mps=self.vel[1], r_radps=0.0)
        noisy = self.vel + self.rng.normal(0.0, self.noise, 2)
        return [Envelope.wrap(topics.SIM_TRUTH, stamp_ns, truth),
                Envelope.wrap(topics.DVL, stamp_ns, DvlSample(u_mps=noisy[0], v_mps=noisy[1]))]

    def step(self, t_ns: int, inbox: Sequence[Envelope]) -> list[Envelope]:
        for env in inbox:  # the latest thrust wins
            thrust: Thrust = env.decode()
            self.force = np.array([thrust.surge_n, thrust.sway_n])
        out = [Envelope.wrap(topics.CLOCK, t_ns, Clock(t_ns=t_ns))]
        if not self.started:
            self.started = True
            return out + self._samples(t_ns)
        dt = self.dt_ns / NS_PER_S
        while self.t_ns + self.dt_ns <= t_ns:
            acc = (self.force - self.damping * self.vel) / self.mass
            self.pos = self.pos + self.vel * dt
            self.vel = self.vel + acc * dt
            self.t_ns += self.dt_ns
            out += self._samples(self.t_ns)
        return out


def make(name: str, ctx: RunContext) -> ToyPlant:
    return ToyPlant(name, ctx.config.toy, rng_for(ctx.seed, name, "dvl-noise"))
