"""GTSAM factors with a calibration variable, and a batch smoother over poses, landmarks and the
calibration (``estimators/calibration.py`` defines the parameters and the calibrated models).

Variables::

    X(k)   Pose2, the robot centre (or, with ``mount``, the sensor pose S = X M of the GTSAM
           smoother, M = Pose2(offset, 0, 0))
    L(j)   Point2, a landmark
    C(0)   Vector (p,), the calibration c; its prior N(c0, diag(sigma^2)) is a PriorFactorVector

Factors (``gtsam.CustomFactor``, analytic Jacobians in GTSAM's tangent spaces: a Pose2's
perturbation xi = (x_body, y_body, theta), P' = P Exp(xi), which is the world-frame perturbation
delta = W(theta) xi to first order, W = blockdiag(R(theta), 1); Point2 and Vector: additive):

* odometry, keys (X(k-1), X(k), C(0)), control u of step k-1: the prediction
  x_hat = g(x_{k-1}, a(u, c)) of the calibrated motion model, and the error in the frame of
  x_{k-1}::

      e = ( R(theta_{k-1})^T (p_k - p_hat),  wrap(theta_k - theta_hat) )      (3,)

  whose covariance does not depend on the heading: Sigma = V0 M(u) V0^T + floor, V0 = dg/du at
  the zero pose (logged control, calibration at its prior mean) -- the frame of the motion
  models' V. Over the controls of several predictions without a correction between them, the
  prediction is the calibrated motion chained (:func:`predict_chain`) and Sigma accumulates
  each control's term carried to the end of the chain;
* observation, keys (X(k), L(j), C(0)), z = (range, bearing)::

      e = wrap_bearing(z - h_c(x_k, m_j, c))      (2,),   noise diag(sigma_r^2, sigma_b^2)

The GTSAM smoother (``estimators/gtsam_smoother.py``, section "Self-calibration") builds its
graph from these factors when ``calibrate`` is set: C(0) with its prior beside the start prior,
the calibrated odometry factor over each step's controls, the calibrated observation factor, and
its association on the calibrated model (innovations, pre-gate, JCBB, revision) with C(0) in the
joint marginals; its ``finish`` reports the calibration with the batch marginal's sigmas.
:func:`smooth_with_calibration` is the same batch on given associations (an oracle run), without
the smoother's association.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, L, X

from .calibration import Calibration
from .gtsam_frames import ODOMETRY_FLOOR, body_to_world, mount
from .gtsam_marginals import Marginals
from .models import wrap_angle

CALIBRATION_KEY = C(0)

def _pose_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _robot(value: gtsam.Pose2, offset: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The robot-centre pose (3,) of a pose variable and d(world perturbation of the robot
    centre) / d(the variable's tangent) (3, 3)."""
    if offset is None:
        x = _pose_array(value)
        return x, body_to_world(x[2])
    Xp = value.compose(mount(offset).inverse())
    x = _pose_array(Xp)
    # X = S M^-1: xi_X = Ad(M) xi_S (compose's Jacobian w.r.t. its first argument)
    return x, body_to_world(x[2]) @ mount(offset).AdjointMap()


def odometry_covariance(calib: Calibration, u: np.ndarray, floor: tuple[float, float]
                        ) -> np.ndarray:
    """Sigma (3, 3): V0 M(u) V0^T + diag(f_xy^2, f_xy^2, f_th^2), V0 = d g(0, a(u, c0)) / du.

    u (k,) one control, or (m, k) the controls of m predictions without a correction between
    them (the smoother then has one pose variable for all of them): each control's term is
    carried to the end of the chain by the calibrated motion model's G, Sigma <- G Sigma G^T +
    V0 M V0^T + floor, from the zero pose; (0, k), no control: the floor alone."""
    U = np.atleast_2d(np.asarray(u, dtype=float))
    floor_cov = np.diag([floor[0] ** 2, floor[0] ** 2, floor[1] ** 2])
    x = np.zeros(3)
    total: np.ndarray | None = None
    for ui in U:
        G, V, _ = calib.motion_jacobians(x, ui, calib.prior_mean)
        cov = V @ calib.motion.control_covariance(ui) @ V.T
        term = 0.5 * (cov + cov.T) + floor_cov
        total = term if total is None else G @ total @ G.T + term
        x = calib.move(x, ui, calib.prior_mean)
    # no control (a correction without a prediction): no motion, the floor alone
    return floor_cov if total is None else total


def predict_chain(calib: Calibration, x: np.ndarray, u: np.ndarray, c: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The calibrated motion over one control u (k,) or a chain (m, k): the predicted pose (3,),
    d pred / dx (3, 3) and d pred / dc (3, p), world-frame perturbations; (0, k): x itself."""
    pred = np.asarray(x, dtype=float)
    G = np.eye(3)
    Cc = np.zeros((3, calib.dim))
    for ui in np.atleast_2d(np.asarray(u, dtype=float)):
        Gi, _, Ci = calib.motion_jacobians(pred, ui, c)
        Cc = Gi @ Cc + Ci
        G = Gi @ G
        pred = calib.move(pred, ui, c)
    return pred, G, Cc


def odometry_error(calib: Calibration, u: np.ndarray, xa: np.ndarray, xb: np.ndarray,
                   c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """e (3,) of the odometry factor for robot-centre poses xa, xb (3,) (world frame) and
    calibration c (p,); with de/dxa (3, 3), de/dxb (3, 3) (world-frame perturbations) and
    de/dc (3, p). u: one control (k,) or a chain (m, k) (:func:`predict_chain`)."""
    pred, G, Cc = predict_chain(calib, xa, u, c)
    ca, sa = math.cos(xa[2]), math.sin(xa[2])
    Rt = np.array([[ca, sa], [-sa, ca]])
    dRt = np.array([[-sa, ca], [-ca, -sa]])            # d R^T / d theta_a
    d = xb[:2] - pred[:2]
    e = np.array([*(Rt @ d), wrap_angle(xb[2] - pred[2])])
    Ja = np.zeros((3, 3))
    Ja[:2, :] = -Rt @ G[:2, :]
    Ja[:2, 2] += dRt @ d
    Ja[2, :] = -G[2, :]
    Jb = np.zeros((3, 3))
    Jb[:2, :2] = Rt
    Jb[2, 2] = 1.0
    Jc = np.vstack([-Rt @ Cc[:2, :], -Cc[2:3, :]])
    return e, Ja, Jb, Jc


def observation_error(calib: Calibration, z: np.ndarray, x: np.ndarray, m: np.ndarray,
                      c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """e = z - h_c(x, m, c) (2,), bearing wrapped; de/dx (2, 3) (world), de/dm (2, 2),
    de/dc (2, p)."""
    zh = calib.measure(x, m, c)
    e = np.array([z[0] - zh[0], wrap_angle(z[1] - zh[1])])
    Hx, Hm, Hc = calib.measurement_jacobians(x, m, c)
    return e, -Hx, -Hm, -Hc


def _keys(keys: list[int], key_c: int | None) -> list[int]:
    return keys if key_c is None else [*keys, key_c]


def odometry_factor(key_a: int, key_b: int, key_c: int | None, calib: Calibration,
                    u: np.ndarray, floor: tuple[float, float], offset: float | None = None
                    ) -> gtsam.CustomFactor:
    """The calibrated odometry factor between pose variables key_a, key_b (Pose2; sensor poses
    when ``offset`` is given) and the calibration key_c (Vector; None: the calibration held at
    its prior mean, a two-pose factor); u: one control (k,) or a chain (m, k)."""
    u = np.array(u, dtype=float)
    noise = gtsam.noiseModel.Gaussian.Covariance(odometry_covariance(calib, u, floor))

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        xa, Wa = _robot(v.atPose2(keys[0]), offset)
        xb, Wb = _robot(v.atPose2(keys[1]), offset)
        c = calib.prior_mean if key_c is None else v.atVector(keys[2])
        e, Ja, Jb, Jc = odometry_error(calib, u, xa, xb, c)
        if H is not None:
            H[0] = Ja @ Wa
            H[1] = Jb @ Wb
            if key_c is not None:
                H[2] = Jc
        return e

    return gtsam.CustomFactor(noise, _keys([key_a, key_b], key_c), error)


def observation_factor(key_x: int, key_l: int, key_c: int | None, calib: Calibration,
                       z: np.ndarray,
                       noise: gtsam.noiseModel.Base | None = None, offset: float | None = None
                       ) -> gtsam.CustomFactor:
    """The calibrated range-bearing factor of observation z (2,) between a pose variable key_x
    (Pose2; a sensor pose when ``offset`` is given), landmark key_l (Point2) and the calibration
    key_c (Vector; None: held at its prior mean). Noise: the sensor's diag(sigma_r, sigma_b)
    unless given."""
    z = np.array(z, dtype=float)
    if noise is None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([calib.sensor.sigma_range, calib.sensor.sigma_bearing]))

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        x, W = _robot(v.atPose2(keys[0]), offset)
        m = np.asarray(v.atPoint2(keys[1]), dtype=float)
        c = calib.prior_mean if key_c is None else v.atVector(keys[2])
        e, Jx, Jm, Jc = observation_error(calib, z, x, m, c)
        if H is not None:
            H[0] = Jx @ W
            H[1] = Jm
            if key_c is not None:
                H[2] = Jc
        return e

    return gtsam.CustomFactor(noise, _keys([key_x, key_l], key_c), error)


@dataclass
class CalibratedSmoothing:
    """The batch solution: poses (T, 3) after each step (robot centre), landmarks {id: (2,)},
    the calibration c (p,) and its marginal covariance (p, p), and the report."""

    poses: np.ndarray
    landmarks: dict[int, np.ndarray]
    c: np.ndarray
    c_cov: np.ndarray
    calibration: dict[str, dict[str, float]]
    iterations: int
    error: float


def smooth_with_calibration(log: Any, calib: Calibration | None, start_pose: np.ndarray,
                            start_cov: np.ndarray, associations: np.ndarray,
                            floor: tuple[float, float] | None = None,
                            max_iterations: int = 100) -> CalibratedSmoothing:
    """Levenberg-Marquardt over poses X(0..T), landmarks and C(0) with given associations.

    log: a :class:`comparisons.logs.Log` (controls, observations); calib: the calibration to
    estimate (None: the nominal models, the same factors without C(0)); associations (N,): the
    landmark id of every observation (< 0: not used), e.g. the log's true ids (an oracle run).
    Initial values: dead reckoning with the prior mean, each landmark from its first
    observation.
    """
    if floor is None:
        floor = (ODOMETRY_FLOOR * log.sensor.sigma_range,
                 ODOMETRY_FLOOR * log.sensor.sigma_bearing)
    if calib is None:
        calib = Calibration((), np.zeros(0), np.zeros(0), log.motion, log.sensor)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    c0 = calib.prior_mean.copy()
    key_c = CALIBRATION_KEY if calib.dim else None
    if key_c is not None:
        values.insert(key_c, c0)
        graph.add(gtsam.PriorFactorVector(key_c, c0,
                                          gtsam.noiseModel.Diagonal.Sigmas(calib.prior_sigma)))
    cov0 = np.asarray(start_cov, dtype=float) + np.diag([floor[0] ** 2, floor[0] ** 2,
                                                          floor[1] ** 2])
    x = np.asarray(start_pose, dtype=float)
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*map(float, x)),
                                     gtsam.noiseModel.Gaussian.Covariance(cov0)))
    values.insert(X(0), gtsam.Pose2(*map(float, x)))
    seen: set[int] = set()
    for k in range(log.num_steps):
        u = log.controls[k]
        graph.add(odometry_factor(X(k), X(k + 1), key_c, calib, u, floor))
        x = calib.move(x, u, c0)
        values.insert(X(k + 1), gtsam.Pose2(*map(float, x)))
        lo, hi = log.obs_start[k], log.obs_start[k + 1]
        for i in range(lo, hi):
            j = int(associations[i])
            if j < 0:
                continue
            z = log.obs_z[i]
            if j not in seen:
                seen.add(j)
                values.insert(L(j), gtsam.Point2(*calib.inverse(x, z, c0)[0]))
            graph.add(observation_factor(X(k + 1), L(j), key_c, calib, z))
    lm_params = gtsam.LevenbergMarquardtParams()
    lm_params.setMaxIterations(max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params)
    result = optimizer.optimize()
    poses = np.array([_pose_array(result.atPose2(X(k + 1))) for k in range(log.num_steps)])
    poses[:, 2] = wrap_angle(poses[:, 2])
    c, c_cov = c0, np.zeros((0, 0))
    if key_c is not None:
        c = np.asarray(result.atVector(key_c), dtype=float)
        c_cov = Marginals(graph, result).marginalCovariance(key_c)
    return CalibratedSmoothing(
        poses, {j: np.asarray(result.atPoint2(L(j)), dtype=float) for j in sorted(seen)}, c,
        c_cov, calib.report(c, c_cov), optimizer.iterations(), graph.error(result))


__all__ = ["CALIBRATION_KEY", "CalibratedSmoothing", "observation_error",
           "observation_factor", "odometry_covariance", "odometry_error", "odometry_factor",
           "predict_chain", "smooth_with_calibration"]
