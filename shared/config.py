"""vmnav configuration: one pydantic model per subsystem under a `BaseSettings` root.

Every number that steers behaviour is a named, typed field with its unit in the name and its
default here (the paper's value where the paper gives one). Sources, strongest first: explicit
overrides (CLI flags), environment variables (`VMNAV_RUN__SEED=3`), a TOML/JSON file
(`--config FILE`), these defaults. A run writes its resolved config into its recording.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from vmnav.shared.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RunConfig(_Section):
    seed: int = Field(0, ge=0, description="master seed; every random draw derives from it")
    tick_hz: float = Field(10.0, gt=0, description="lockstep tick rate of the clock master, Hz")
    max_sim_time_s: float = Field(600.0, gt=0, description="a run stops at this simulated time, s")
    stall_timeout_s: float = Field(
        120.0, gt=0, description="wall seconds without progress before a run is declared stalled"
    )
    startup_timeout_s: float = Field(
        60.0, gt=0, description="wall seconds for every service process to come up"
    )

    @property
    def tick_ns(self) -> int:
        return round(1e9 / self.tick_hz)


class ZenohConfig(_Section):
    config_file: Path | None = Field(
        None, description="a Zenoh JSON5 config for every session (distributed runs, TLS, auth)"
    )
    router_endpoint: str = Field(
        "", description="the router to connect to; empty: the launcher hosts one on loopback"
    )
    listen_endpoint: str = Field(
        "tcp/127.0.0.1:0", description="where service peers listen (loopback only by default)"
    )
    publish_data_topics: bool = Field(
        False, description="publish every data topic on its own key from the first tick, "
        "whether or not a subscriber outside the run has been heard of yet (a live viewer "
        "that must not miss the goal); off: only once one has"
    )
    external: tuple[str, ...] = Field(
        (), description="services the launcher does not start: it waits (run."
        "startup_timeout_s) for each to join, run elsewhere as `vmnav service NAME`"
    )
    fork_server: bool = Field(
        True, description="start the services by forking them from one server process that "
        "has imported the built-in services' modules once (Python's multiprocessing "
        "forkserver), not as a fresh interpreter each: on 2 cores the imports were most of the "
        "start-up (4.8 s instead of 6.3 s). Forked services that have not all come up within "
        "fork_startup_timeout_s are stopped and started again as fresh interpreters (seen "
        "once in four test runs before that fallback: no forked service reached its "
        "launcher). Off: `python -m vmnav.shared.zenoh_service` per service"
    )
    fork_startup_timeout_s: float = Field(
        30.0, gt=0, description="s: how long forked services get to come up before the "
        "launcher stops them, and the fork server, and starts fresh interpreters instead "
        "(which get run.startup_timeout_s)"
    )


class RecorderConfig(_Section):
    chunk_size_bytes: int = Field(
        1 << 20, gt=0, description="MCAP chunk size; a killed recorder keeps every closed chunk"
    )
    compression: str = Field("zstd", pattern="^(zstd|lz4|none)$")
    viz: bool = Field(True, description="also record the Foxglove-native viz/* topics")
    sonar_every: int = Field(
        1, ge=0, description="record every n-th sonar image (0: none). Below 1, the recording "
        "no longer feeds an offline SLAM re-run such as `vmnav bench slam`"
    )
    viz_graph_period_s: float = Field(
        10.0, ge=0, description="simulated seconds between viz/keyframes and 95 % ellipses"
    )


class ToyConfig(_Section):
    """The toy plant and controller that exercise the bus until the real services land."""

    mass_kg: float = Field(100.0, gt=0, description="toy plant mass")
    damping_ns_per_m: float = Field(50.0, ge=0, description="toy plant linear damping")
    velocity_noise_mps: float = Field(0.05, ge=0, description="toy DVL white noise sigma")
    sample_hz: float = Field(50.0, gt=0, description="toy plant integration and DVL rate")
    target_xy_m: tuple[float, float] = (20.0, 10.0)
    gain_n_per_m: float = Field(10.0, ge=0, description="toy controller position gain")
    gain_ns_per_m: float = Field(60.0, ge=0, description="toy controller velocity gain")
    tolerance_m: float = Field(0.5, gt=0, description="toy controller: target reached within")
    load_bytes: int = Field(1024, ge=0, description="payload size of each toy load service")


class VehicleConfig(_Section):
    """3-DOF (surge, sway, yaw) Fossen model of a RexROV2-class vehicle.

    Rigid-body mass and yaw inertia, linear surge/sway damping: the RexROV2 description of
    UUV Simulator (m = 1862.87 kg, Izz = 691.23 kg m^2, Xu = 74.82 N s/m, Yv = 69.48 N s/m).
    Added mass, yaw and quadratic damping: the RexROV hydrodynamic model of UUV Simulator, on
    which RexROV2's is based. Saturation: what RexROV2's six horizontal-plane thrusters give,
    rounded down (documented estimate, not a datasheet figure).
    """

    mass_kg: float = Field(1862.87, gt=0)
    inertia_z_kgm2: float = Field(691.23, gt=0)
    added_mass_surge_kg: float = Field(779.79, ge=0)
    added_mass_sway_kg: float = Field(1222.0, ge=0)
    added_inertia_yaw_kgm2: float = Field(224.32, ge=0)
    damping_surge_ns_per_m: float = Field(74.82, ge=0)
    damping_sway_ns_per_m: float = Field(69.48, ge=0)
    damping_yaw_nms_per_rad: float = Field(105.0, ge=0)
    quad_damping_surge_ns2_per_m2: float = Field(748.22, ge=0)
    quad_damping_sway_ns2_per_m2: float = Field(992.53, ge=0)
    quad_damping_yaw_nms2_per_rad2: float = Field(523.27, ge=0)
    max_surge_n: float = Field(1500.0, gt=0, description="surge force saturation")
    max_sway_n: float = Field(1000.0, gt=0, description="sway force saturation")
    max_yaw_nm: float = Field(800.0, gt=0, description="yaw moment saturation")
    radius_m: float = Field(1.3, gt=0, description="collision radius (half of RexROV2's 2.6 m)")


class SonarConfig(_Section):
    """Forward-looking imaging sonar (paper Sec. V-A: 30 m, -65..+65 deg, 5 Hz, sigma_r 0.2 m,
    sigma_theta 0.02 rad; beams and bins are those of an Oculus-class multibeam, downsampled)."""

    rate_hz: float = Field(5.0, gt=0)
    range_max_m: float = Field(30.0, gt=0)
    range_min_m: float = Field(0.5, ge=0)
    aperture_min_deg: float = -65.0
    aperture_max_deg: float = 65.0
    n_beams: int = Field(128, ge=2)
    n_bins: int = Field(150, ge=2)
    sigma_range_m: float = Field(0.2, ge=0)
    sigma_bearing_rad: float = Field(0.02, ge=0)
    rays_per_beam: int = Field(3, ge=1, description="sub-rays across each beam's width")
    spread_beams: float = Field(1.0, ge=0, description="beam spreading, Gaussian sigma in beams")
    spread_bins: float = Field(1.0, ge=0, description="pulse spreading, Gaussian sigma in bins")
    return_gain: float = Field(220.0, gt=0, description="intensity of a normal-incidence return")
    attenuation_per_m: float = Field(0.01, ge=0, description="two-way loss, fraction per metre")
    speckle: bool = Field(True, description="multiply returns by unit-mean exponential speckle")
    noise_level: float = Field(6.0, ge=0, description="mean background (Rayleigh) intensity")
    clutter_per_image: float = Field(3.0, ge=0, description="mean clutter blobs per image")
    clutter_level: float = Field(90.0, ge=0, description="peak clutter intensity")


class DvlConfig(_Section):
    """DVL (paper: 50 Hz, sigma 0.1 m/s). On top of the paper's white noise, a scale factor error
    and a bias, each a first-order Gauss-Markov process: real DVLs are specified to a few tenths
    of a percent plus a few mm/s, and it is these slow errors, not white noise, that make dead
    reckoning drift by metres per 100 m."""

    rate_hz: float = Field(50.0, gt=0)
    sigma_mps: float = Field(0.1, ge=0)
    scale_sigma: float = Field(0.01, ge=0, description="scale-factor error, stationary sigma")
    scale_tau_s: float = Field(600.0, gt=0)
    bias_sigma_mps: float = Field(0.01, ge=0)
    bias_tau_s: float = Field(300.0, gt=0)


class ImuConfig(_Section):
    """IMU / AHRS heading (paper: 7 Hz, sigma 0.015 rad), with a slowly wandering heading bias
    (1.5 deg stationary sigma, 15 min correlation: a magnetically aided AHRS near steel
    structures) that bends a dead-reckoned track by a few metres per 100 m."""

    rate_hz: float = Field(7.0, gt=0)
    sigma_yaw_rad: float = Field(0.015, ge=0)
    sigma_yaw_rate_radps: float = Field(0.002, ge=0)
    heading_bias_sigma_rad: float = Field(0.026, ge=0)
    heading_bias_tau_s: float = Field(900.0, gt=0)


class SimConfig(_Section):
    step_hz: float = Field(50.0, gt=0, description="fixed integration step of the vehicle model")
    truth_hz: float = Field(50.0, gt=0, description="rate of sim/truth")
    vehicle: VehicleConfig = VehicleConfig()
    sonar: SonarConfig = SonarConfig()
    dvl: DvlConfig = DvlConfig()
    imu: ImuConfig = ImuConfig()


class ControlConfig(_Section):
    """Pure-pursuit guidance and velocity PIDs."""

    pose_source: str = Field("slam/pose", pattern="^(slam/pose|sim/truth)$",
                             description="where guidance reads the vehicle pose")
    cruise_speed_mps: float = Field(1.0, gt=0)
    lookahead_m: float = Field(6.0, gt=0)
    max_yaw_rate_radps: float = Field(0.25, gt=0)
    slow_down_m: float = Field(6.0, ge=0, description="speed ramps down over the path's last m")
    surge_kp: float = Field(1200.0, ge=0, description="N per m/s")
    surge_ki: float = Field(150.0, ge=0, description="N per m")
    sway_kp: float = Field(1500.0, ge=0, description="N per m/s")
    sway_ki: float = Field(150.0, ge=0)
    yaw_kp: float = Field(5000.0, ge=0, description="N m per rad/s")
    yaw_ki: float = Field(200.0, ge=0)
    integral_limit: float = Field(2.0, gt=0, description="anti-windup bound on each integral")


Sigmas3 = tuple[float, float, float]


class CfarConfig(_Section):
    """SOCA-CFAR along range in each beam (smallest-of cell averaging: robust next to walls)."""

    training_cells: int = Field(12, ge=1, description="per side")
    guard_cells: int = Field(3, ge=0, description="per side")
    false_alarm_rate: float = Field(1e-3, gt=0, lt=1)
    intensity_floor: int = Field(60, ge=0, le=255, description="ignore cells below this")


class SlamConfig(_Section):
    """Sonar SLAM (Bruce, Wang et al. JOE 2022, as summarised in the paper's Sec. IV-A)."""

    cfar: CfarConfig = CfarConfig()
    feature_returns: str = Field("first", pattern="^(first|all)$", description="first: one "
                                 "point per beam, at the centre of its first run of CFAR "
                                 "detections; all: every detected cell")
    voxel_m: float = Field(0.3, gt=0, description="feature point down-sampling")
    outlier_radius_m: float = Field(1.0, gt=0)
    outlier_min_neighbors: int = Field(2, ge=0)
    keyframe_distance_m: float = Field(3.0, gt=0, description="Bruce: every 3-4 m ...")
    keyframe_angle_deg: float = Field(30.0, gt=0, description="... or 30 deg")
    prior_sigmas: Sigmas3 = Field((0.1, 0.1, 0.01), description="start pose: m, m, rad")
    odometry_sigmas: Sigmas3 = Field((0.2, 0.2, 0.005), description="m, m, rad per keyframe. "
                                     "Bruce: (0.2, 0.2, 0.02); on vmnav's sensors dead "
                                     "reckoning errs 0.046 m and 0.0025 rad per keyframe "
                                     "(RMS, three explorations), so 0.02 rad claims 8x the "
                                     "heading error and lets sequential ICP (0.008-0.010 rad) "
                                     "override the IMU's heading")
    icp_sigmas: Sigmas3 = Field(
        (0.3, 0.3, 0.02), description="m, m, rad. Bruce publishes (0.1, 0.1, 0.01); on vmnav's "
        "simulated sonar, sequential ICP errs by 0.15-0.35 m (median) per keyframe, and a "
        "tighter noise lets that error override the much better DVL odometry")
    dead_reckoning_bias: bool = Field(True, description="dead reckoning estimates the AHRS "
                                      "heading's bias as a state (Gauss-Markov, the sigma and "
                                      "correlation time of sim.imu, the sensor's spec) instead "
                                      "of following it: services/slam/ekf.py")
    dead_reckoning_rate_hold: bool = Field(False, description="the heading's process noise "
                                           "counts each yaw-rate sample's noise over its "
                                           "whole hold, the IMU's sample interval (the "
                                           "gyro's true random walk); off: per DVL step, which "
                                           "understates it 7x (heading NEES 4.7-6.9 over an "
                                           "exploration). Off by default: on, loops more than "
                                           "1 m off get in on more priors (4 of 9 priors "
                                           "without one, 5 of 9 with a 30 m rival window in "
                                           "view, against 8 of 9 off; README, The priors)")
    heading_sigma_rad: float = Field(0.0, ge=0, description="absolute heading factor per "
                                     "keyframe from the IMU, rad; 0 (default): none, the "
                                     "paper's model (prior, odometry, ICP and loop factors "
                                     "only). Its bias is slow, so a value must be inflated "
                                     "well past the white noise (e.g. 0.05)")
    ahrs_bias_factors: bool = Field(False, description="the AHRS heading as a factor per "
                                    "keyframe, its bias a variable of the graph (a "
                                    "Gauss-Markov process of sim.imu's spec, as dead "
                                    "reckoning's filter models it: services/slam/ahrs.py), so "
                                    "the graph knows the heading to the bias's spread. Off "
                                    "(default): the paper's model. Not with the em planner")
    sequential_keyframes: int = Field(3, ge=1, description="match against the previous few")
    icp_max_distance_m: float = Field(1.5, gt=0, description="correspondence distance")
    normal_neighbors: int = Field(20, ge=3, description="points in each target point's "
                                  "neighbourhood for its line normal (point-to-line ICP)")
    icp_min_fitness: float = Field(0.5, gt=0, le=1, description="overlap needed to accept")
    icp_min_points: int = Field(20, ge=3)
    icp_max_correction_m: float = Field(0.3, gt=0, description="reject matches farther off "
                                        "the dead-reckoned guess")
    icp_max_correction_deg: float = Field(8.0, gt=0)
    loop_search_radius_m: float = Field(15.0, gt=0, description="old keyframes whose estimate "
                                        "lies this close, plus loop_gate_sigmas of the two "
                                        "marginals, are loop candidates")
    loop_gate_sigmas: float = Field(5.0, ge=0, description="Bruce: candidates within 5 sigma "
                                    "of the position marginals beyond the search radius")
    loop_min_separation: int = Field(15, ge=1, description="keyframes between loop ends")
    loop_candidates: int = Field(2, ge=1, description="closest candidates tried per keyframe, "
                                 "each more than loop_submap_keyframes from the others (a "
                                 "neighbour's target is nearly the same submap)")
    loop_max_heading_deg: float = Field(30.0, gt=0, description="candidates only from "
                                        "similar headings: views 30-60 deg apart share little "
                                        "of the 130 deg aperture, and their best fit can be a "
                                        "wrong face (the marina's pier head: 8-9 m off at 60)")
    loop_submap_keyframes: int = Field(5, ge=0, description="old keyframes each side in the "
                                       "loop target")
    loop_source_keyframes: int = Field(4, ge=0, description="keyframes before the new one "
                                       "that join its scan as the loop source (more structure, "
                                       "fewer ambiguous matches)")
    loop_heading_sigma_deg: float = Field(2.0, gt=0, description="how well the estimate knows "
                                          "a loop's relative heading (the IMU's heading bias "
                                          "wanders by about this between visits): a prior in "
                                          "the loop ICP")
    loop_point_sigma_m: float = Field(0.3, gt=0, description="spread of a sonar point about "
                                      "its surface, to weigh that prior against the points")
    loop_refine_distance_m: float = Field(0.5, gt=0, description="a second ICP with this "
                                          "correspondence distance refines each loop match")
    loop_coarse_points: int = Field(400, ge=10, description="the source is thinned to this "
                                    "many points for the first ICP and the restarts")
    loop_restart_m: float = Field(1.5, gt=0, description="repeatability test: ICP again from "
                                  "the match moved this far along +-x and +-y ...")
    loop_max_spread_m: float = Field(0.3, gt=0, description="... and reject the loop when any "
                                     "restart ends farther than this from the match, along "
                                     "the directions it fixes (more than one answer: an "
                                     "ambiguous match)")
    loop_restart_deg: float = Field(2.0, ge=0, description="heading repeatability test: ICP "
                                    "again, with no heading prior, from the match turned this "
                                    "far either way (the heading prior's sigma); reject the "
                                    "loop when it ends farther than loop_max_spread_m away "
                                    "along the fixed directions (the points fit a valley of "
                                    "heading and offset together, and the IMU's heading prior, "
                                    "off by 3-4.5 deg between the marina's laps, picks its "
                                    "end). On the nine priors: worst loop <= 1 m on 4 of 9 "
                                    "instead of 1, NEES unchanged. 0: off")
    loop_restart_one_direction: bool = Field(False, description="a match that fixes both "
                                             "directions but whose restarts come back along "
                                             "its strongest one only (a quay wall with a "
                                             "dock's ends along it) is kept as a match of that "
                                             "one direction (False: rejected). Off: SLAM "
                                             "re-run with it on the nine priors doubles the "
                                             "loops, and the mean RMSE falls 3.59 to 3.23 m "
                                             "(marina seed 2: 10.5 to 4.5 m), but the worst "
                                             "loop is under 1 m on 3 of 9 instead of 8 "
                                             "(bridge-tunnel seed 0: 10.2 m, a bent off)")
    loop_degenerate_ratio: float = Field(0.05, gt=0, lt=1, description="a match fixes only "
                                         "one direction when the other has less than this "
                                         "share of its information (a straight wall: the "
                                         "offset across it, not along it)")
    loop_free_sigma_m: float = Field(100.0, gt=0, description="sigma of a loop factor along "
                                     "the direction its match leaves free (no information)")
    loop_search_m: float = Field(4.0, ge=0, description="sampled search half-width at least, m")
    loop_search_max_m: float = Field(12.0, ge=0, description="... and at most (3 sigma "
                                     "between): wide enough to find a revisit after ~10 m "
                                     "of drift; the rival test rejects what repeats inside")
    loop_search_step_m: float = Field(0.5, gt=0)
    loop_rival_max_m: float = Field(15.0, ge=0, description="uniqueness test: look for rival "
                                    "alignments as far as 3 sigma of the estimate, at most this. "
                                    "30 (the sonar's range) re-run on the nine priors: fish "
                                    "farm seed 0's graph 2.32 to 5.00 m, the loops it rejects "
                                    "were right; with dead_reckoning_rate_hold it stops "
                                    "bridge-tunnel seed 1's loops a bent (18 m) off")
    loop_rival_exclude_m: float = Field(3.0, gt=0, description="a rival lies at least this far "
                                        "from the match")
    loop_max_rival_ratio: float = Field(0.9, gt=0, description="reject a loop when a rival "
                                        "puts this share of the match's points near the target "
                                        "(within loop_refine_distance_m)")
    loop_rival_in_view: bool = Field(False, description="the uniqueness test scores a rival "
                                     "on the source points it lays where the target's sonar "
                                     "looked, as a share of them (registration.Seen), so that "
                                     "structure one period away is a rival even where the "
                                     "shifted source hangs off the end of the target's view "
                                     "(tests/test_loops.py: a trestle one bent off; it needs "
                                     "loop_rival_max_m beyond the period). Off: re-run on the "
                                     "nine priors with loop_rival_max_m = 30 it rejects right "
                                     "loops too (3x dead reckoning on 2 of 9 instead of 3; "
                                     "with dead_reckoning_rate_hold as well, 4 of 9, but loops "
                                     "within 1 m on 5 of 9 instead of 8: README, The priors)")
    loop_rival_min_overlap: float = Field(0.5, gt=0, le=1, description="... a shift that keeps "
                                          "less than this share of the source in the target's "
                                          "view is no rival")
    loop_inlier_m: float = Field(1.5, gt=0, description="a point within this of the target "
                                 "counts for the sampled search's consensus")
    loop_search_deg: float = Field(4.0, ge=0, description="heading half-width of the sampled "
                                   "search around the estimate's relative heading")
    loop_search_step_deg: float = Field(1.0, gt=0)
    loop_min_fitness: float = Field(0.75, gt=0, le=1, description="share of the source within "
                                    "icp_max_distance_m of the target after the match")
    loop_min_points: int = Field(40, ge=3)
    loop_min_same_side: float = Field(0.9, ge=0, le=1, description="share of a loop match's "
                                      "points whose surface both sensors see from the same "
                                      "side (opposite faces of a pier: no)")
    loop_sigmas: Sigmas3 = Field(
        (0.3, 0.3, 0.02), description="m, m, rad: the floor of a loop factor's noise, added "
        "to its match's inflated covariance; the same as icp_sigmas (Bruce's heading, 0.02 "
        "rad). Measured on the nine built-in priors' loops: heading errors 0.7-1.8 deg rms, "
        "0.64-1.39 times their factors' sigma (about honest); a 2 deg floor made them "
        "0.37-0.79 (underconfident) and moved graph NEES by less than 0.4")
    loop_covariance_inflation: float = Field(10.0, ge=1, description="match covariances "
                                             "(ICP and loops): sonar points are not "
                                             "independent: inflate the match covariance")
    loop_spread_over_ticks: bool = Field(True, description="verify loop candidates one stage "
                                         "per tick until the next keyframe (False: all at the "
                                         "keyframe; the same result, one slow tick)")
    pcm_chi2: float = Field(11.34, gt=0, description="chi2(0.99, 3), Bruce's PCM threshold")
    pcm_min_clique: int = Field(3, ge=1, description="consistent loops (of distinct new "
                                "keyframes) needed to accept")
    pcm_window: int = Field(10, ge=1, description="keyframes a candidate waits for partners")
    marginals_recent: int = Field(30, ge=1, description="after a keyframe without loop "
                                  "closures, the marginals of this many keyframes before it "
                                  "are recomputed (after a loop closure too, and the older "
                                  "ones over the ticks after it: marginals_per_tick)")
    marginals_per_tick: int = Field(10, ge=0, description="after a loop closure, the "
                                    "marginals older than the marginals_recent are "
                                    "recomputed this many per tick between keyframes, newest "
                                    "first (0: all at the loop's keyframe)")
    robust_kernel: str = Field("cauchy:1.0", description="for loop factors; '' for none")
    occupancy_resolution_m: float = Field(0.2, gt=0, description="paper: 0.2 m")
    occupancy_hit: float = Field(0.85, gt=0, description="log-odds added at a return")
    occupancy_miss: float = Field(0.4, gt=0, description="log-odds removed along a beam")
    occupancy_clamp: float = Field(5.0, gt=0)
    occupancy_free_step_m: float = Field(0.6, gt=0, description="free-space sample spacing")
    occupancy_margin_m: float = Field(20.0, ge=0, description="grid extends past the world")
    occupancy_move_m: float = Field(0.1, gt=0, description="a submap moves with its keyframe "
                                    "once the keyframe (or its scan's far end) moved this far")
    occupancy_move_deg: float = Field(0.5, gt=0, description="... or turned this much")
    graph_whole_every: int = Field(20, ge=1, description="keyframes: the whole graph goes out "
                                   "on slam/graph at every this many (and when half its "
                                   "keyframes changed), what changed on slam/graph_patch at "
                                   "the others; 1: whole always")
    occupancy_placements_per_tick: int = Field(40, ge=0, description="a loop closure that "
                                               "moves more submaps than this (placements: "
                                               "two per moved submap, one each when the grid "
                                               "is laid afresh) moves them over the ticks "
                                               "after its keyframe, this many per tick, and "
                                               "the grid goes out when they are done (0: all "
                                               "at the keyframe)")
    occupancy_whole_every: int = Field(20, ge=1, description="keyframes: the whole grid goes "
                                       "out on slam/occupancy at every this many, the changed "
                                       "cells on slam/occupancy_patch at the others (the "
                                       "window holding them, -1 where unchanged); 1: whole "
                                       "always")


class MapperConfig(_Section):
    """The virtual map (paper Sec. IV-D; Wang & Englot's virtual map)."""

    resolution_m: float = Field(2.0, gt=0, description="paper: the occupancy map downsampled "
                                "from 0.2 m to 2 m")
    prior_sigma_m: float = Field(3.0, gt=0, description="Sigma_0 = sigma_0^2 I, 'conservatively "
                                 "high' (Wang & Englot: 3 m)")
    occupied_percent: int = Field(65, ge=0, le=100, description="a fine cell at least this "
                                  "likely occupied makes its coarse cell occupied")
    free_percent: int = Field(35, ge=0, le=100, description="... at most this likely: free")
    beam_step_deg: float = Field(1.0, gt=0, description="beams cast through the coarse grid")
    ray_step_m: float = Field(1.0, gt=0, description="sample spacing along a beam")
    rebuild_on_graph: bool = Field(False, description="the paper builds once per planning run; "
                                   "rebuilding on every new graph is the online-update option")
    cap_at_prior: bool = Field(True, description="a cell is never reported less certain than the "
                               "prior: an observation from a badly localised keyframe replaces "
                               "the prior only where it is better (else unobserved water would "
                               "look safer than observed)")


class PlannerConfig(_Section):
    """The receding-horizon planner (paper Sec. IV-B, IV-C, Algorithm 1)."""

    strategy: str = Field("vm", pattern=r"^[A-Za-z0-9_.\-]+$", description="vm: the paper's "
                          "virtual-map utility; vm-rel: each crossed cell counted relative to "
                          "the map's best cell (length never a reward); vm-heading: each cell's "
                          "uncertainty from the keyframes of about the heading the path crosses "
                          "it in (not the paper's); vm-heading-rel: vm-heading's maps counted "
                          "as vm-rel counts cells; vm-rel-search, vm-heading-rel-search: "
                          "vm-rel and vm-heading-rel with one more candidate, the roadmap path "
                          "of best utility (not the paper's); sd: shortest distance; "
                          "em: full belief propagation (the `em` section); another name: a "
                          "strategy installed under the `vmnav.strategies` entry points")
    d_sd_m: float = Field(25.0, gt=0, description="paper: shortest-distance action this far "
                          "along the A* path")
    n_sd: int = Field(1, ge=1, description="paper: N_sd = 1 (more: at 2 d_sd, 3 d_sd, ...)")
    n_pr: int = Field(5, ge=0, description="paper: N_pr = 5 place-revisiting actions")
    r_pr_m: float = Field(15.0, gt=0, description="paper: revisiting radius r_pr")
    d_pr_m: float = Field(10.0, ge=0, description="minimum separation of place-revisiting "
                          "actions (the paper names it d_pr, gives no value)")
    alpha_per_m: float = Field(3.0, ge=0, description="paper: alpha = 3, distance weight of the "
                               "utility, per metre")
    clusters: int = Field(20, ge=1, description="k of the k-means over occupied cells (the "
                          "paper gives no value)")
    cluster_cell_m: float = Field(2.0, gt=0, description="occupied cells pooled to this size "
                                  "before k-means")
    circle_samples: int = Field(36, ge=1, description="candidate poses per revisiting circle")
    revisit_exclusion_m: float = Field(15.0, ge=0, description="no place-revisiting action "
                                       "within this of the vehicle or of a place already "
                                       "revisited (each place is revisited once)")
    roadmap_milestones: int = Field(2000, ge=10, description="PRM milestones, sampled once per "
                                    "mission")
    roadmap_neighbors: int = Field(10, ge=1, description="PRM: nearest neighbours tried per "
                                   "milestone")
    roadmap_star: bool = Field(False, description="PRM* instead of PRM")
    clearance_m: float = Field(3.0, ge=0, description="keep this far from occupied cells")
    clearance_sigmas: float = Field(2.0, ge=0, description="the clearance grows by this many "
                                    "standard deviations of the position estimate (the major "
                                    "axis of the pose marginal), so that a vehicle less sure "
                                    "where it is keeps farther from what it has mapped; 0: a "
                                    "fixed clearance")
    clearance_max_m: float = Field(8.0, ge=0, description="the grown clearance at most; where "
                                   "no route keeps it, the planner steps down to halfway and "
                                   "then to clearance_m")
    occupied_percent: int = Field(85, ge=0, le=100, description="an occupancy cell at least this "
                                  "likely occupied is an obstacle: 85 % takes two returns more "
                                  "than misses, because CFAR's false alarms (1e-3 of ~19 000 "
                                  "cells) put single returns all over the open water")
    edge_step_m: float = Field(0.5, gt=0, description="edges are checked every this far")
    utility_step_m: float = Field(0.5, gt=0, description="paths are sampled every this far to "
                                  "find the virtual-map cells they cross")
    heading_sector_deg: float = Field(15.0, gt=0, le=360, description="vm-heading, "
                                      "vm-heading-rel and vm-heading-rel-search (not the "
                                      "paper's): one virtual map per heading sector this wide, "
                                      "each from the keyframes within slam.loop_max_heading_deg "
                                      "of its centre")
    connect_neighbors: int = Field(8, ge=1, description="roadmap nodes tried when connecting a "
                                   "position (vehicle, action, goal) to the roadmap")
    waypoint_tolerance_m: float = Field(3.0, gt=0, description="replan when the estimate is this "
                                        "close to the current action's waypoint")
    max_replans: int = Field(500, ge=1, description="a mission that needs more fails")


class EmConfig(_Section):
    """The EM baseline planner: belief propagation along each candidate (the paper's Sec. V
    comparison, after Wang & Englot's EM exploration as in Bruce). Keyframe rule and factor
    noise are the SLAM's own (`slam`); alpha is `planner.alpha_per_m`."""

    p_detect: float = Field(0.3, gt=0, le=1, description="Bruce: probability that a predicted "
                            "scan match is found; a predicted loop's noise is the loop noise / "
                            "p_detect (sigmas x sqrt(1 / p_detect))")
    min_points: int = Field(50, ge=1, description="Bruce: map points a match needs; a predicted "
                            "keyframe gets an ICP factor (and may close a loop) when it sees at "
                            "least min_points / p_detect of them")
    point_voxel_m: float = Field(0.5, gt=0, description="Bruce: the map points (here the "
                                 "occupancy map's obstacle cells) down-sampled to this")
    cells: str = Field("all", pattern="^(all|non-free)$", description="the virtual-map cells "
                       "U_EM sums log det over: all (Wang & Englot's virtual landmarks: every "
                       "cell; seeing open water again counts too) or non-free (occupied or "
                       "unknown, as Bruce's code sums)")
    marginal_tolerance: float = Field(0.01, ge=0, description="a keyframe's marginal counts as "
                                      "changed (and the virtual-map cells it observes are fused "
                                      "again) when its log det moves by more than this")


ROUTES = ("explore", "goal1", "goal2", "goal3", "planner")
"""What guidance follows (`mission.route`); `vmnav drive --route` takes all but the planner's."""


class MissionConfig(_Section):
    world: str = Field("marina", description="built-in world name or a world .toml file")
    route: str = Field("explore", pattern=f"^({'|'.join(ROUTES)})$",
                       description="'explore', 'goal1' / 'goal2' / 'goal3' (a straight line), "
                       "or 'planner' (follow planner/path to the goal)")
    goal: int = Field(0, ge=0, le=3, description="the world's goal 1, 2 or 3 a planned mission "
                      "heads for; 0: none")
    goals: tuple[int, ...] = Field((), description="the world's goals a planned mission visits "
                                   "in this order, e.g. [3, 1]; empty: `goal` alone")
    prior: Path | None = Field(None, description="the prior exploration recording a mission "
                               "starts SLAM and the virtual map from")
    explore_steer_on: str = Field("truth", pattern="^(truth|slam)$", description="what guidance "
                                  "steers on in an exploration. truth: teleoperated, as the "
                                  "paper's explorations were (the operator sees where the "
                                  "vehicle is; SLAM still sees only the sensors); slam: on "
                                  "slam/pose, an autonomous exploration")


class VmnavConfig(BaseSettings):
    """The resolved configuration of one run."""

    model_config = SettingsConfigDict(
        env_prefix="VMNAV_", env_nested_delimiter="__", extra="forbid", frozen=True
    )

    run: RunConfig = RunConfig()
    zenoh: ZenohConfig = ZenohConfig()
    recorder: RecorderConfig = RecorderConfig()
    toy: ToyConfig = ToyConfig()
    sim: SimConfig = SimConfig()
    control: ControlConfig = ControlConfig()
    slam: SlamConfig = SlamConfig()
    mapper: MapperConfig = MapperConfig()
    planner: PlannerConfig = PlannerConfig()
    em: EmConfig = EmConfig()
    mission: MissionConfig = MissionConfig()
    services: dict[str, str] = Field(
        default_factory=dict, description="swapped services: NAME = \"module:factory\" or the "
        "name of a factory installed under the `vmnav.services` entry points (vmnav services)"
    )

    def with_overrides(self, **sections: dict[str, Any]) -> VmnavConfig:
        """A copy with some fields of some sections replaced, validated."""
        return _validate(_merge(self.model_dump(), sections))

    def to_json(self) -> str:
        return self.model_dump_json()


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`, nested dicts merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _validate(data: dict[str, Any]) -> VmnavConfig:
    try:
        return VmnavConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"config {where}: {first['msg']} (got {first.get('input')!r})") from None


def load_config(path: Path | None = None, **sections: dict[str, Any]) -> VmnavConfig:
    """Defaults < file < environment < `sections` overrides."""
    file_data: dict[str, Any] = {}
    if path is not None:
        file_data = _read_file(Path(path))
    try:
        env_cfg = VmnavConfig(**file_data)  # environment variables win over the file
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"config {where}: {first['msg']}") from None
    return env_cfg.with_overrides(**sections) if sections else env_cfg


def config_from_json(text: str) -> VmnavConfig:
    """Rebuild a resolved config (from a run manifest or a recording), ignoring the environment."""
    return VmnavConfig.model_validate_json(text)  # validation alone reads no environment


def with_file(config: VmnavConfig, path: Path) -> VmnavConfig:
    """`config` with the values a TOML or JSON file sets replacing its own; the rest kept (a
    recording's config with a few values changed, say)."""
    return config.with_overrides(**_read_file(Path(path)))


def _read_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        if path.suffix == ".toml":
            return tomllib.loads(path.read_text())
        if path.suffix == ".json":
            return json.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"config file {path} is not valid {path.suffix[1:].upper()}: {exc}"
        ) from None
    raise ConfigError(f"config file {path}: use a .toml or .json file")
