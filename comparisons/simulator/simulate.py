"""simulate(scenario, rng) -> Log: the true trajectory, controls, observations and ground truth.

Everything is drawn from the one ``rng``, in a fixed order (landmark layout, then the trajectory's
control noise step by step, then the observations), so the same scenario and seed give the same
log. The generating noise is exactly the noise model the log declares:

* step k: the controller commands u_k (logged as the control); the true control is a draw
  u_k' ~ N(u_k, M(u_k)) from the motion model's ``control_covariance``; the true pose is
  x_k = move(x_{k-1}, u_k') with x_{-1} = the scenario's start pose (the log's start pose);
* the observations of step k are made from x_k (see ``sensing``); ground truth is x_k
  (robot centre, with heading) and the true association of every observation.

A scenario's ``[calibration]`` makes the robot miscalibrated while the log declares the nominal
constants: the true pose is x_k = g(x_{k-1}, a(u_k', c)) and the observations are the calibrated
measurement model's (``estimators/calibration.py``), c the scenario's true values, recorded in
``info["calibration_truth"]`` (every parameter of the log's models: nominal where none is
injected).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from comparisons.logs.log import Log
from estimators.calibration import MOTION_PARAMETERS, SENSOR_PARAMETERS, Calibration, nominal

from .controller import WaypointFollower, command_control
from .scenario import DEFAULT_SCENARIO, Scenario, load_scenario
from .sensing import simulate_observations
from .world import make_landmarks

# The start pose is known exactly; a tiny prior keeps the covariance positive definite
# (the same as the Lego reader's, in the scenario's own length unit).
START_COV = np.diag([1e-6, 1e-6, 1e-10])


def true_calibration(scenario: Scenario) -> tuple[Calibration, np.ndarray] | None:
    """The scenario's calibration errors as a calibration over all its parameters and their true
    values c, or None when the scenario has none."""
    if scenario.calibration is None:
        return None
    names = tuple(scenario.calibration)
    calib = Calibration(names, np.zeros(len(names)), np.ones(len(names)), scenario.motion,
                        scenario.sensor)
    return calib, np.array([scenario.calibration[n] for n in calib.names])


def simulate_trajectory(scenario: Scenario, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(commanded controls (T, k), true poses after each step (T, 3))."""
    motion = scenario.motion
    truth = true_calibration(scenario)
    follower = WaypointFollower(scenario.waypoints, scenario.loop, scenario.speed,
                                scenario.max_turn, scenario.turn_gain, scenario.waypoint_radius)
    T = scenario.steps
    controls = np.zeros((T, motion.control_dim))
    poses = np.zeros((T, 3))
    pose = np.array(scenario.start, dtype=float)
    for k in range(T):  # closed loop: each command depends on the pose the last one produced
        travel, turn = follower.command(pose)
        u = command_control(motion, travel, turn)
        true_u = motion.sample_controls(u, 1, rng)[0]
        pose = (motion.move(pose, true_u) if truth is None
                else truth[0].move(pose, true_u, truth[1]))
        controls[k] = u
        poses[k] = pose
    return controls, poses


def simulate(scenario: Scenario, rng: np.random.Generator) -> Log:
    """A simulated log of ``scenario``; all randomness from ``rng``."""
    landmarks = make_landmarks(scenario, rng)
    landmark_ids = np.arange(len(landmarks), dtype=np.int64)
    controls, poses = simulate_trajectory(scenario, rng)
    obs = simulate_observations(poses, landmarks, landmark_ids, scenario.sensor,
                                scenario.min_range, scenario.detection_probability,
                                scenario.clutter_rate, rng, true_calibration(scenario))
    T = scenario.steps
    obs_start = np.concatenate([[0], np.cumsum(np.bincount(obs.steps, minlength=T))]).astype(
        np.int64)
    info = {
        "format": "simulated",
        "scenario": scenario.name,
        "visible": obs.visible,
        "true_detections": obs.detected,
        "missed_detections": obs.visible - obs.detected - obs.discarded_negative,
        "discarded_negative_ranges": obs.discarded_negative,
        "clutter": obs.clutter,
        "detection_probability": scenario.detection_probability,
        "clutter_rate": scenario.clutter_rate,
        "min_range": scenario.min_range,
    }
    # every parameter of the robot's models, nominal where no error is injected: on a simulated
    # log the truth of each is known
    truth = {n: nominal(n) for n in (*MOTION_PARAMETERS.get(scenario.motion.name, ()),
                                     *SENSOR_PARAMETERS)}
    truth.update(scenario.calibration or {})
    info["calibration_truth"] = truth
    return Log(
        name=scenario.name,
        length_unit=scenario.length_unit,
        timestamps=scenario.dt * np.arange(1, T + 1),
        controls=controls,
        obs_start=obs_start,
        obs_z=obs.z,
        motion=scenario.motion,
        sensor=scenario.sensor,
        start_pose=np.array(scenario.start, dtype=float),
        start_cov=START_COV.copy(),
        truth_xy=poses[:, :2].copy(),
        truth_heading=poses[:, 2].copy(),
        truth_point="centre",
        landmarks=landmarks,
        landmark_ids=landmark_ids,
        truth_ids=obs.truth_ids,
        min_likelihood=scenario.min_likelihood,
        info=info,
    )


def simulate_seeded(scenario: Scenario | str, seed: int) -> Log:
    """simulate() with ``numpy.random.default_rng(seed)``, the seed recorded in ``info``."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    log = simulate(scenario, np.random.default_rng(seed))
    return replace(log, info={**log.info, "seed": seed})


def default_log(seed: int = 1) -> Log:
    """The embedded default log of ``slam-compare run``: the ``arena`` scenario, generated now."""
    return simulate_seeded(DEFAULT_SCENARIO, seed)
