"""Builds the simulator of a run from its config: the world, the vehicle, the sensors, each
sensor with its own seeded generators."""

from __future__ import annotations

from vmnav.services.sim.core import Sim, SimModels
from vmnav.services.sim.geometry import WorldGeometry
from vmnav.services.sim.sensors import DvlModel, ImuModel
from vmnav.services.sim.sonar import SonarModel
from vmnav.services.sim.vehicle import VehicleParams
from vmnav.shared import topics
from vmnav.shared.rng import rng_for
from vmnav.shared.wiring import RunContext
from vmnav.shared.world import load_world


def make(name: str, ctx: RunContext) -> Sim:
    cfg = ctx.config.sim
    world = load_world(ctx.config.mission.world)
    geometry = WorldGeometry(world)
    seed = ctx.seed
    models = SimModels(
        params=VehicleParams.from_config(cfg.vehicle),
        geometry=geometry,
        dvl=DvlModel(cfg.dvl, rng_for(seed, name, "dvl-noise"), rng_for(seed, name, "dvl-drift")),
        imu=ImuModel(cfg.imu, rng_for(seed, name, "imu-noise"), rng_for(seed, name, "imu-drift")),
        sonar=SonarModel(cfg.sonar, geometry, rng_for(seed, name, "sonar")),
        radius_m=cfg.vehicle.radius_m,
    )
    start = (world.start.x_m, world.start.y_m, world.start.yaw_rad)
    rates = {topics.SIM_TRUTH: cfg.truth_hz, topics.DVL: cfg.dvl.rate_hz,
             topics.IMU: cfg.imu.rate_hz, topics.SONAR: cfg.sonar.rate_hz}
    return Sim(name, models, start, cfg.step_hz, rates)
