"""The path-following controller and the conversion of (travel, turn) commands into controls.

The controller steers the *true* pose towards the current waypoint (an external guide, so that
the robot stays on the scenario's path however noisy its motion is). Each step it commands::

    e      = wrap(atan2(target - position) - theta)      heading error
    turn   = clip(turn_gain * e, -max_turn, max_turn)
    travel = speed * max(cos(e), MIN_SPEED_FRACTION)     slow down while turning towards it

A waypoint within ``waypoint_radius`` is reached and the next one becomes the target (cyclically
when the path loops; a path that does not loop ends with the robot standing still).
"""

from __future__ import annotations

import math

import numpy as np

from estimators.models import DifferentialDrive, MotionModel, OdometryIncrement, wrap_angle

MIN_SPEED_FRACTION = 0.25


def command_control(motion: MotionModel, travel: float, turn: float) -> np.ndarray:
    """The control (k,) of ``motion`` that drives an arc of length ``travel`` turning by ``turn``."""
    if isinstance(motion, DifferentialDrive):
        half = 0.5 * turn * motion.wheel_gauge
        return np.array([travel - half, travel + half])
    if isinstance(motion, OdometryIncrement):
        # The arc's chord: length travel * sin(turn/2) / (turn/2), direction turn/2.
        chord = travel * float(np.sinc(turn / (2.0 * math.pi)))
        return np.array([chord * math.cos(0.5 * turn), chord * math.sin(0.5 * turn), turn])
    raise TypeError(f"no controller command for motion model {motion.name!r}")


class WaypointFollower:
    """Follows waypoints (W, 2) from a pose; ``command(pose)`` gives (travel, turn) for a step."""

    def __init__(self, waypoints: np.ndarray, loop: bool, speed: float, max_turn: float,
                 turn_gain: float, waypoint_radius: float) -> None:
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.loop = loop
        self.speed = speed
        self.max_turn = max_turn
        self.turn_gain = turn_gain
        self.radius = waypoint_radius
        self.target = 0
        self.done = False
        self.reached = 0

    def command(self, pose: np.ndarray) -> tuple[float, float]:
        if self.done:
            return 0.0, 0.0
        delta = self.waypoints[self.target] - pose[:2]
        while math.hypot(*delta) < self.radius:
            self.reached += 1
            if self.target == len(self.waypoints) - 1 and not self.loop:
                self.done = True
                return 0.0, 0.0
            self.target = (self.target + 1) % len(self.waypoints)
            delta = self.waypoints[self.target] - pose[:2]
            if len(self.waypoints) == 1:
                break
        e = float(wrap_angle(math.atan2(delta[1], delta[0]) - pose[2]))
        turn = float(np.clip(self.turn_gain * e, -self.max_turn, self.max_turn))
        travel = self.speed * max(math.cos(e), MIN_SPEED_FRACTION)
        return travel, turn
