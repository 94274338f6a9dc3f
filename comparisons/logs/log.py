"""The one log type: what every reader produces and every estimator run consumes.

A log is a sequence of T steps. Step k holds a control (applied first: predict) and the
observations made at the end of the step (then: correct). Observations are stored flat, as N rows
of (range, bearing) in the sensor frame, with ``obs_start`` (T + 1,) giving each step's slice.

Ground truth is optional and never given to an estimator (except ``truth_ids`` in an oracle run):
    truth_xy       (T, 2)  position of ``truth_point`` ("sensor" or "centre"), NaN where unknown
    truth_heading  (T,)    heading (rad), NaN where unknown or not measured
    landmarks      (L, 2)  true landmark positions, with ``landmark_ids`` (L,)
    truth_ids      (N,)    true landmark id of each observation; CLUTTER for a false detection,
                           UNKNOWN where the log cannot tell
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from estimators.models import (
    MotionModel,
    RangeBearingSensor,
    expected_measurement,
    measurement_residual,
    sensor_position,
)

CLUTTER = -1
UNKNOWN = -2


@dataclass(frozen=True)
class Log:
    name: str
    length_unit: str
    timestamps: np.ndarray
    controls: np.ndarray
    obs_start: np.ndarray
    obs_z: np.ndarray
    motion: MotionModel
    sensor: RangeBearingSensor
    start_pose: np.ndarray | None = None
    start_cov: np.ndarray | None = None
    truth_xy: np.ndarray | None = None
    truth_heading: np.ndarray | None = None
    truth_point: str = "centre"
    landmarks: np.ndarray | None = None
    landmark_ids: np.ndarray | None = None
    truth_ids: np.ndarray | None = None
    min_likelihood: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = len(self.timestamps)
        if self.controls.shape != (T, self.motion.control_dim):
            raise ValueError(f"controls must be ({T}, {self.motion.control_dim}), got {self.controls.shape}")
        if self.obs_start.shape != (T + 1,) or self.obs_start[0] != 0:
            raise ValueError("obs_start must be (T + 1,) offsets starting at 0")
        if self.obs_start[-1] != len(self.obs_z) or np.any(np.diff(self.obs_start) < 0):
            raise ValueError("obs_start must be non-decreasing and end at the number of observations")
        if self.truth_ids is not None and len(self.truth_ids) != len(self.obs_z):
            raise ValueError("truth_ids must have one entry per observation")
        if self.truth_point not in ("centre", "sensor"):
            raise ValueError("truth_point must be 'centre' or 'sensor'")

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)

    @property
    def num_observations(self) -> int:
        return len(self.obs_z)

    def observations(self, step: int) -> np.ndarray:
        """The (n_k, 2) range-bearing observations of one step."""
        return self.obs_z[self.obs_start[step] : self.obs_start[step + 1]]

    def observation_truth(self, step: int) -> np.ndarray | None:
        """The (n_k,) true landmark ids of one step's observations, or None."""
        if self.truth_ids is None:
            return None
        return self.truth_ids[self.obs_start[step] : self.obs_start[step + 1]]

    @property
    def obs_step(self) -> np.ndarray:
        """The step index of every observation, (N,)."""
        return np.repeat(np.arange(self.num_steps), np.diff(self.obs_start))

    @property
    def reference(self) -> str:
        """What the log's truth is where it is a computed reference in place of a measurement
        (``info["reference"]``, e.g. Victoria Park's known-association optimum); "" for a
        measured ground truth. The names below follow it."""
        return str(self.info.get("reference") or "")

    @property
    def truth_adjective(self) -> str:
        """"reference" or "true": the truth's pose and map in figures, tables and the console."""
        return "reference" if self.reference else "true"

    @property
    def truth_name(self) -> str:
        """What the log's truth is called: "reference" or "ground truth"."""
        return "reference" if self.reference else "ground truth"

    @property
    def truth_landmarks_name(self) -> str:
        """The true landmarks' name: "reference landmarks" or "true landmarks"."""
        return f"{self.truth_adjective} landmarks"

    @property
    def reference_note(self) -> str:
        """For a log with a :attr:`reference`, what it is and what the metrics mean against it
        (the report and summary.md say it); "" for a measured ground truth."""
        if not self.reference:
            return ""
        return (f"This log has no ground truth: its reference is a {self.reference}. ATE is the "
                "distance to that reference, and association accuracy the agreement with the "
                "file's own associations.")

    @property
    def has_truth_heading(self) -> bool:
        return self.truth_heading is not None and bool(np.any(np.isfinite(self.truth_heading)))

    def truth_point_of(self, poses: np.ndarray) -> np.ndarray:
        """The point the ground truth measures (sensor or robot centre) for robot-centre poses."""
        if self.truth_point == "sensor":
            return sensor_position(poses, self.sensor.offset)
        return np.asarray(poses, dtype=float)[..., :2]

    def head(self, steps: int) -> Log:
        """The first ``steps`` steps (all of the log when it has fewer)."""
        steps = min(int(steps), self.num_steps)
        n = int(self.obs_start[steps])
        cut: dict[str, Any] = {"timestamps": self.timestamps[:steps],
                               "controls": self.controls[:steps],
                               "obs_start": self.obs_start[: steps + 1], "obs_z": self.obs_z[:n]}
        for name in ("truth_xy", "truth_heading"):
            value = getattr(self, name)
            if value is not None:
                cut[name] = value[:steps]
        if self.truth_ids is not None:
            cut["truth_ids"] = self.truth_ids[:n]
        return replace(self, **cut)

    def with_observations(self, obs_start: np.ndarray, obs_z: np.ndarray,
                          truth_ids: np.ndarray | None, **info: Any) -> Log:
        """A copy with other observations (used by perturbations), info updated."""
        return replace(self, obs_start=obs_start, obs_z=obs_z, truth_ids=truth_ids,
                       info={**self.info, **info})

    def summary(self) -> dict[str, Any]:
        """The ``log`` section of metrics.json."""
        return {
            "name": self.name,
            "steps": self.num_steps,
            "observations": self.num_observations,
            "length_unit": self.length_unit,
            "motion_model": self.motion.to_dict(),
            "sensor": self.sensor.to_dict(),
            "truth_point": self.truth_point,
            "has_truth_heading": self.has_truth_heading,
            "true_landmarks": None if self.landmarks is None else len(self.landmarks),
            "has_truth_associations": self.truth_ids is not None,
            **self.info,
        }


def true_centre_poses(log: Log) -> np.ndarray:
    """The true robot-centre poses (T, 3) of a log (NaN where unknown).

    A log whose truth measures the sensor point gets the centre x - d (cos theta, sin theta),
    d the sensor offset; that needs the true heading, as every pose here does.
    """
    if log.truth_xy is None or not log.has_truth_heading:
        raise ValueError(f"log {log.name!r} has no true positions and headings")
    heading = np.asarray(log.truth_heading, dtype=float)
    xy = np.asarray(log.truth_xy, dtype=float)
    if log.truth_point == "sensor":
        xy = xy - log.sensor.offset * np.column_stack([np.cos(heading), np.sin(heading)])
    return np.column_stack([xy, heading])


def truth_residuals(log: Log) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The residuals against the truth of the observations of a known, mapped landmark at a
    step with a finite true pose: (rows (K,) their indices among the log's observations,
    z_true (K, 2) = h(x_true, m_true) of the shared measurement model, dz (K, 2) = z - z_true,
    bearing wrapped), x_true the robot-centre pose (:func:`true_centre_poses`)."""
    if log.landmarks is None or log.landmark_ids is None or log.truth_ids is None:
        raise ValueError(f"log {log.name!r} has no true landmarks or associations")
    poses = true_centre_poses(log)[log.obs_step]
    rows = np.flatnonzero(np.isin(log.truth_ids, log.landmark_ids)
                          & np.all(np.isfinite(poses), axis=1))
    order = np.argsort(log.landmark_ids)
    m = log.landmarks[order[np.searchsorted(log.landmark_ids[order], log.truth_ids[rows])]]
    z_true = expected_measurement(poses[rows], m, log.sensor.offset)
    return rows, z_true, measurement_residual(log.obs_z[rows], z_true)
