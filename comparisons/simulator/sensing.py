"""Sensor simulation: detections of the true landmarks and clutter, from true poses.

For every step k with true robot-centre pose x_k and every landmark m_j:

* z_hat = h(x_k, m_j) (the shared measurement model; with a calibration (c, its true values)
  the calibrated one, h_c(x_k, m_j, c) of ``estimators/calibration.py``); the landmark is
  *visible* when z_hat is in the sensor's field of view and min_range <= range <= max_range;
* a visible landmark is detected with probability ``detection_probability``; its observation is
  z = z_hat + N(0, Q), Q = diag(sigma_range^2, sigma_bearing^2), bearing wrapped;
  a sensor reports no negative range, so the (rare) draws with range < 0 are discarded and counted;
* clutter: Poisson(clutter_rate) false detections per step, uniform in measurement space:
  range ~ U[min_range, max_range], bearing ~ U[fov_min, fov_max]; truth id CLUTTER.

Observations of a step are sorted by bearing (as a scanner sweeps), so their order tells nothing
about which are clutter. The work is vectorized over blocks of steps x landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comparisons.logs.log import CLUTTER
from estimators.calibration import Calibration
from estimators.models import RangeBearingSensor, expected_measurement, wrap_angle

BLOCK_ELEMENTS = 2_000_000  # steps x landmarks per vectorized block (bounds memory)


@dataclass
class SimulatedObservations:
    """steps (N,), z (N, 2), truth_ids (N,) sorted by step then bearing; counts for the record."""

    steps: np.ndarray
    z: np.ndarray
    truth_ids: np.ndarray
    visible: int
    detected: int
    discarded_negative: int
    clutter: int


def simulate_observations(poses: np.ndarray, landmarks: np.ndarray, landmark_ids: np.ndarray,
                          sensor: RangeBearingSensor, min_range: float,
                          detection_probability: float, clutter_rate: float,
                          rng: np.random.Generator,
                          calibration: tuple[Calibration, np.ndarray] | None = None
                          ) -> SimulatedObservations:
    """Observations of the true ``poses`` (T, 3) of the ``landmarks`` (L, 2); see module doc.
    ``calibration``: the sensor's true calibration (the model and c), None: nominal."""
    T, L = len(poses), len(landmarks)
    block = max(1, BLOCK_ELEMENTS // max(L, 1))
    sigma = np.array([sensor.sigma_range, sensor.sigma_bearing])
    parts_s, parts_z, parts_id = [], [], []
    visible = detected = negative = clutter = 0
    for a in range(0, T, block):
        b = min(T, a + block)
        if L:
            if calibration is None:
                z_hat = expected_measurement(poses[a:b, None, :], landmarks[None, :, :],
                                             sensor.offset)
            else:
                z_hat = calibration[0].measure(poses[a:b, None, :], landmarks[None, :, :],
                                               calibration[1])
            vis = sensor.in_field_of_view(z_hat) & (z_hat[..., 0] >= min_range)
            s_idx, l_idx = np.nonzero(vis)
            keep = rng.random(len(s_idx)) < detection_probability
            s_idx, l_idx = s_idx[keep], l_idx[keep]
            z = z_hat[s_idx, l_idx] + rng.standard_normal((len(s_idx), 2)) * sigma
            z[:, 1] = wrap_angle(z[:, 1])
            ok = z[:, 0] >= 0.0
            visible += len(keep)
            detected += int(ok.sum())
            negative += int((~ok).sum())
            parts_s.append(s_idx[ok] + a)
            parts_z.append(z[ok])
            parts_id.append(np.asarray(landmark_ids)[l_idx[ok]])
        n_clutter = rng.poisson(clutter_rate, b - a) if clutter_rate > 0 else np.zeros(b - a, int)
        C = int(n_clutter.sum())
        clutter += C
        cz = np.column_stack([rng.uniform(min_range, sensor.max_range, C),
                              rng.uniform(sensor.fov_min, sensor.fov_max, C)])
        parts_s.append(np.repeat(np.arange(a, b), n_clutter))
        parts_z.append(cz)
        parts_id.append(np.full(C, CLUTTER))
    steps = np.concatenate(parts_s).astype(np.int64)
    z = np.concatenate(parts_z).reshape(-1, 2)
    ids = np.concatenate(parts_id).astype(np.int64)
    order = np.lexsort((z[:, 1], steps))
    return SimulatedObservations(steps[order], z[order], ids[order], visible, detected, negative,
                                 clutter)
