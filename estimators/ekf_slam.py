"""EKF-SLAM on filterpy: one Gaussian over robot pose and map, one sequence of associations.

State and covariance (M landmarks, n = 3 + 2 M)::

    x (n,)   = [x, y, theta, l1x, l1y, ..., lMx, lMy]     robot centre, then landmark positions
    P (n, n) = joint covariance (pose block P[:3, :3], landmark k at rows/cols 3 + 2k, 4 + 2k)

Prediction (filterpy ``predict``): x_pose <- g(x_pose, u), the shared motion model's ``move``
(heading wrapped); F (n, n) = blockdiag(G, I), G = dg/dpose (3, 3); Q (n, n) = V M V^T padded with
zeros, V = dg/du (3, k), M = control covariance (k, k). Landmarks do not move.

Correction (filterpy ``update``), one observation z = (range, bearing) at a time: H (2, n) is zero
except dh/dpose (2, 3) in columns 0-2 and dh/dlandmark (2, 2) in the landmark's two columns;
R = sensor.Q (2, 2); the residual wraps the bearing. filterpy updates the covariance in Joseph
form, P = (I - K H) P (I - K H)^T + K R K^T; it is symmetrised afterwards.

Association (one single sequence), against the landmarks that existed at the start of the step,
with S = H P H^T + R (2, 2), which includes the pose uncertainty and the pose-landmark
correlation:

* ``assignment = "sequential"``: each observation scored and decided alone
  (:func:`estimators.association.choose_landmark`) and its update applied before the next one is
  scored (the IKG reference's order);
* ``assignment = "exclusive"``: the step's observations scored together against the step's
  prior and assigned under mutual exclusion (:func:`estimators.association.assign_exclusive`);
  an observation whose acceptable landmarks all went to others is dropped;
* ``association = "jcbb"``: joint compatibility branch and bound (:func:`estimators.jcbb.jcbb`)
  on the joint innovation of the step's pairings with the full joint covariance, seeded with the
  choice under mutual exclusion. ``jcbb_objective = "likelihood"`` (the default): the jointly
  compatible hypothesis of largest likelihood ratio against ``min_likelihood`` as the density of
  an observation of no mapped landmark; ``"pairings"``: the most pairings (Neira & Tardos). An
  observation that was individually compatible but left out of the joint hypothesis is dropped.

The chosen updates are then applied one after the other (each re-linearised at the current
state). Observations paired with no landmark start new ones, appended to the state (see
:meth:`EKFSLAM._add_landmark`). Landmark management (existence counters, M-of-N confirmation)
is the shared policy of ``estimators/landmarks.py``; a dropped landmark's rows and columns are
marginalised out. ``outlier_probability`` refuses an update whose NIS is beyond that chi-square
quantile, with given associations too.

Self-calibration (``calibrate``, ``estimators/calibration.py``): the p calibration parameters c
sit between the pose and the landmarks, x = [pose (3), c (p), landmarks], with the priors as their
initial covariance and a constant-parameter process model (c_k = c_{k-1}, no process noise).
The prediction uses the calibrated motion model g(x, a(u, c)): F's pose rows gain the block
C = dg/dc (3, p); Q = V M(u) V^T with V = dg/du at the logged control. Every measurement model
evaluation (update, association, new landmarks, JCBB) uses the calibrated h_c(x, m, c), whose
H gains dh_c/dc (2, p) in c's columns. The landmarks start at index r = 3 + p.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from .association import NEW_LANDMARK, assign_exclusive, chi2_gate, choose_landmark
from .base import Estimate, Estimator, FinalEstimate, StepAssociations
from .calibration import Calibration, calibration_of
from .jcbb import jcbb, null_density, pair_innovations
from .landmarks import KEEP_ALL, OracleLandmarks, policy_of
from .models import (
    MotionModel,
    expected_measurement,
    gaussian_log_likelihood,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    jacobian_landmark,
    jacobian_pose,
    mahalanobis_squared,
    measurement_residual,
    wrap_angle,
)
from .params import EKFParams

POSE_DIM = 3


class SlamEKF(ExtendedKalmanFilter):
    """filterpy's ExtendedKalmanFilter with the motion model's g as the state transition and a
    state that grows and shrinks.

    x is kept as a flat (n,) vector (filterpy's update then works in (n,) throughout).
    """

    def __init__(self, motion: MotionModel, x: np.ndarray, P: np.ndarray,
                 calibration: Calibration | None = None) -> None:
        x = np.asarray(x, dtype=float)
        super().__init__(dim_x=len(x), dim_z=2)
        self.motion = motion
        self.calibration = calibration
        self.set_state(x, P)

    def predict(self, u: Any = 0) -> None:
        """filterpy's prediction, P = F P F^T + Q, for an F that equals the identity outside the
        pose rows (landmarks do not move):

            A = F P:    A[:3] = F[:3] P, the other rows those of P          (3 n^2)
            F P F^T:    (A F^T)[:, :3] = A F[:3]^T, the other columns A's   (3 n^2)

        O(n^2) where the dense product costs n^3; the same sums, so the same numbers up to
        round-off (tests/test_ekf_slam.py compares it with filterpy's own)."""
        self.predict_x(u)
        F3 = self.F[:POSE_DIM]
        A = self.P.copy()
        A[:POSE_DIM] = F3 @ self.P
        B = A.copy()
        B[:, :POSE_DIM] = A @ F3.T
        self.P = B + self.Q
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def update(self, z: np.ndarray, HJacobian: Any, Hx: Any, R: np.ndarray | None = None,
               args: tuple = (), hx_args: tuple = (), residual: Any = np.subtract) -> None:
        """filterpy's EKF update (Joseph form) for an H (2, n) that is zero outside a few
        columns c (the pose and one landmark):

            P H^T = P[:, c] H_c^T (n, 2),  S = H_c (P H^T)[c] + R,  K = P H^T S^-1
            A = (I - K H) P = P - K (P H^T)^T
            P <- A (I - K H)^T + K R K^T = A - (A[:, c] H_c^T) K^T + K R K^T

        O(n^2) per update where filterpy's products cost n^3; the same numbers up to round-off
        (tests/test_ekf_slam.py compares it with filterpy's own update)."""
        R = self.R if R is None else R
        H = HJacobian(self.x, *args)
        cols = np.flatnonzero(np.any(H != 0.0, axis=0))
        Hc = H[:, cols]
        PHT = self.P[:, cols] @ Hc.T
        self.S = Hc @ PHT[cols] + R
        self.SI = np.linalg.inv(self.S)
        self.K = PHT @ self.SI
        self.y = residual(z, Hx(self.x, *hx_args))
        self.x = self.x + self.K @ self.y
        A = self.P - self.K @ PHT.T
        self.P = A - (A[:, cols] @ Hc.T) @ self.K.T + self.K @ R @ self.K.T
        self._log_likelihood = self._likelihood = self._mahalanobis = None
        self.z = np.array(z, dtype=float)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def predict_x(self, u: Any = 0) -> None:
        """x_pose <- g(x_pose, u) with the shared model (heading wrapped), calibrated by the
        state's c when there is one; c and the landmarks stay."""
        x = self.x.copy()
        if self.calibration is None:
            x[:POSE_DIM] = self.motion.move(self.x[:POSE_DIM], u)
        else:
            c = self.x[POSE_DIM:POSE_DIM + self.calibration.dim]
            x[:POSE_DIM] = self.calibration.move(self.x[:POSE_DIM], u, c)
        self.x = x

    def set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        """Replace the state (n,) and covariance (n, n), with n free to differ from before.

        THE one place where filterpy's size-dependent members are resized: filterpy fixes dim_x,
        the identity _I (used by update's Joseph form), F, Q, K and the prior / posterior copies
        at construction; all of them are rebuilt here for the new n. F and Q are set again by
        every prediction; the others are outputs that update overwrites.
        """
        x = np.array(x, dtype=float).reshape(-1)
        P = np.array(P, dtype=float)
        n = len(x)
        if P.shape != (n, n):
            raise ValueError(f"P must be ({n}, {n}) for a state of {n}, got {P.shape}")
        self.dim_x = n
        self.x = x
        self.P = P
        self._I = np.eye(n)
        self.F = np.eye(n)
        self.Q = np.zeros((n, n))
        self.K = np.zeros((n, self.dim_z))
        self.x_prior, self.P_prior = x.copy(), P.copy()
        self.x_post, self.P_post = x.copy(), P.copy()


class EKFSLAM(Estimator):
    """EKF-SLAM with maximum-likelihood (or Mahalanobis-gated) association, one hypothesis.

    Parameters used: motion, sensor, start_pose, start_cov, association, min_likelihood,
    assignment, gate_probability, existence_counters, track_confirmation, outlier_probability,
    jcbb_max_nodes, calibrate, calibration_sigmas (:class:`estimators.params.EKFParams`).
    """

    name = "ekf"

    def __init__(self, params: EKFParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        self.sensor = params.sensor
        self.R = params.sensor.Q
        self.criterion = params.association
        self.gate = chi2_gate(params.gate_probability, 2)
        self.calib = calibration_of(params)
        # r: the robot block (pose, then the calibration), where the landmarks start
        self.r = POSE_DIM + (0 if self.calib is None else self.calib.dim)
        x0, P0 = params.start_pose, params.start_cov
        if self.calib is not None:
            x0 = np.concatenate([x0, self.calib.prior_mean])
            P0 = np.zeros((self.r, self.r))
            P0[:POSE_DIM, :POSE_DIM] = params.start_cov
            P0[POSE_DIM:, POSE_DIM:] = self.calib.prior_cov
        self.ekf = SlamEKF(params.motion, x0, P0, self.calib)
        self.outlier_gate = (np.inf if params.outlier_probability is None
                             else chi2_gate(params.outlier_probability, 2))
        self.policy = policy_of(params)
        self.ids = np.zeros(0, dtype=int)          # (M,) stable landmark ids, by state slot
        self.tracks = self.policy.started(0)       # (M, 3) landmark policy state, by state slot
        self.next_id = 0
        self.removed = 0
        self.oracle = OracleLandmarks()

    # --- state access ---------------------------------------------------------------------
    @property
    def num_landmarks(self) -> int:
        return len(self.ids)

    @property
    def pose(self) -> np.ndarray:
        return self.ekf.x[:POSE_DIM]

    def landmark_means(self) -> np.ndarray:
        """(M, 2) landmark positions."""
        return self.ekf.x[self.r:].reshape(-1, 2)

    def landmark_covs(self) -> np.ndarray:
        """(M, 2, 2) marginal landmark covariances."""
        idx = self.r + 2 * np.arange(self.num_landmarks)[:, None] + np.arange(2)
        return self.ekf.P[idx[:, :, None], idx[:, None, :]]

    # --- measurement model on the full state (filterpy's HJacobian and Hx) -----------------
    def measurement_blocks(self, x: np.ndarray, lm: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h (..., 2), H_r (..., 2, r) = dh / d(pose, c) and H_m (..., 2, 2) = dh / dm of the
        landmarks ``lm`` (..., 2), with the state x's calibration if it has one."""
        pose = x[:POSE_DIM]
        off = self.sensor.offset
        if self.calib is None:
            return (expected_measurement(pose, lm, off), jacobian_pose(pose, lm, off),
                    jacobian_landmark(pose, lm, off))
        c = x[POSE_DIM:self.r]
        Hx, Hm, Hc = self.calib.measurement_jacobians(pose, lm, c)
        return self.calib.measure(pose, lm, c), np.concatenate([Hx, Hc], axis=-1), Hm

    def h_jacobian(self, x: np.ndarray, slot: int) -> np.ndarray:
        """H (2, n): d h / d state for landmark ``slot``, zero outside the robot block (pose,
        calibration) and that landmark."""
        cols = slice(self.r + 2 * slot, self.r + 2 * slot + 2)
        _, Hr, Hm = self.measurement_blocks(x, x[cols])
        H = np.zeros((2, len(x)))
        H[:, :self.r] = Hr
        H[:, cols] = Hm
        return H

    def hx(self, x: np.ndarray, slot: int) -> np.ndarray:
        """h(x) (2,): expected (range, bearing) of landmark ``slot``."""
        lm = x[self.r + 2 * slot : self.r + 2 * slot + 2]
        return self.measurement_blocks(x, lm)[0]

    def innovations(self, z: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Innovation dz (K, 2) and its covariance S = H P H^T + R (K, 2, 2) of observation z (2,)
        against the landmarks in ``slots`` (K,), all at once from the sparse blocks of H; for
        observations z (n, 2), dz is (n, K, 2) (S does not depend on z)."""
        x, P = self.ekf.x, self.ekf.P
        r = self.r
        lm = self.landmark_means()[slots]
        z_hat, Hp, Hl = self.measurement_blocks(x, lm)           # (K, 2), (K, 2, r), (K, 2, 2)
        idx = r + 2 * np.asarray(slots)[:, None] + np.arange(2)  # (K, 2)
        P_pl = np.moveaxis(P[:r][:, idx], 0, 1)                  # (K, r, 2) robot-landmark
        P_ll = P[idx[:, :, None], idx[:, None, :]]               # (K, 2, 2)
        cross = Hp @ P_pl @ np.swapaxes(Hl, -1, -2)
        S = (Hp @ P[:r, :r] @ np.swapaxes(Hp, -1, -2) + cross
             + np.swapaxes(cross, -1, -2) + Hl @ P_ll @ np.swapaxes(Hl, -1, -2) + self.R)
        dz = measurement_residual(np.asarray(z)[..., None, :], z_hat)
        return dz, S

    # --- the estimator interface ---------------------------------------------------------
    def predict(self, control: np.ndarray) -> None:
        control = np.asarray(control, dtype=float)
        motion = self.params.motion
        pose = self.pose.copy()
        n = self.ekf.dim_x
        F = np.eye(n)
        if self.calib is None:
            F[:POSE_DIM, :POSE_DIM] = motion.jacobian_state(pose, control)
            V = motion.jacobian_control(pose, control)
        else:
            G, V, C = self.calib.motion_jacobians(pose, control, self.ekf.x[POSE_DIM:self.r])
            F[:POSE_DIM, :POSE_DIM] = G
            F[:POSE_DIM, POSE_DIM:self.r] = C
        Q = np.zeros((n, n))
        Q[:POSE_DIM, :POSE_DIM] = V @ motion.control_covariance(control) @ V.T
        self.ekf.F, self.ekf.Q = F, Q
        self.ekf.predict(u=control)
        self._symmetrise()

    def correct(self, z: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        n = len(z)
        out = StepAssociations.none(n)
        # Diagnostics: the best candidate's log-likelihood and squared Mahalanobis distance, to
        # see how close true matches come to the threshold as S grows with the pose uncertainty.
        best_ll, best_d2 = np.full(n, np.nan), np.full(n, np.nan)
        candidates = np.arange(self.num_landmarks)   # the landmarks at the start of the step
        if self.policy.needs_visibility and len(candidates):
            z_hat = self.measurement_blocks(self.ekf.x, self.landmark_means())[0]
            self.policy.expected(self.tracks, self.sensor.in_field_of_view(z_hat))
        if self.params.assignment == "sequential" and self.criterion != "jcbb":
            for i in range(n):
                choice = NEW_LANDMARK
                if len(candidates):
                    dz, S = self.innovations(z[i], candidates)
                    ll, d2 = gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S)
                    best_ll[i], best_d2[i] = ll.max(), d2.min()
                    choice = int(choose_landmark(ll, d2, self.criterion,
                                                 self.params.min_likelihood, self.gate))
                self._apply(z[i], i, NEW_LANDMARK if choice < 0 else int(candidates[choice]),
                            out)
        else:
            slots, dropped = self._joint_choice(z, candidates, best_ll, best_d2)
            for i in range(n):
                if not dropped[i]:
                    self._apply(z[i], i, int(slots[i]), out)
        self._prune()
        out.extras = {"best_log_likelihood": best_ll, "best_mahalanobis2": best_d2}
        return out

    def _joint_choice(self, z: np.ndarray, candidates: np.ndarray, best_ll: np.ndarray,
                      best_d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step's observations decided together against the step's prior: the state slot of
        each (NEW_LANDMARK: start one) and whether it is dropped (module docstring)."""
        n, K = len(z), len(candidates)
        slots = np.full(n, NEW_LANDMARK, dtype=int)
        dropped = np.zeros(n, dtype=bool)
        if n == 0 or K == 0:
            return slots, dropped
        dz, S = self.innovations(z, candidates)                                  # (n, K, 2)
        ll = gaussian_log_likelihood(dz, S[None])                                # (n, K)
        d2 = mahalanobis_squared(dz, S[None])                                    # (n, K)
        best_ll[:], best_d2[:] = ll.max(axis=1), d2.min(axis=1)
        if self.criterion == "jcbb":
            if self.calib is None:
                nu, H = pair_innovations(self.pose, self.landmark_means()[candidates], z,
                                         self.sensor.offset)
            else:
                nu, H = self.calib.pair_innovations(self.pose, self.landmark_means()[candidates],
                                                    z, self.ekf.x[POSE_DIM:self.r])
            idx = np.r_[0:self.r, (self.r + 2 * candidates[:, None] + np.arange(2)).ravel()]
            # the choice under mutual exclusion is the incumbent the joint search must beat
            start = assign_exclusive(ll, d2, "mahalanobis", self.params.min_likelihood,
                                     self.gate).landmark
            result = jcbb(nu, H, self.ekf.P[np.ix_(idx, idx)], self.R,
                          self.params.gate_probability, max_nodes=self.params.jcbb_max_nodes,
                          initial=start, null_density=null_density(self.params))
            choice, displaced = result.landmark, result.displaced
        else:
            choice, displaced = assign_exclusive(ll, d2, self.criterion,
                                                 self.params.min_likelihood, self.gate)
        paired = choice >= 0
        slots[paired] = candidates[choice[paired]]
        return slots, np.asarray(displaced, dtype=bool)

    def _apply(self, z: np.ndarray, i: int, slot: int, out: StepAssociations) -> None:
        """Observation i updates landmark ``slot`` (refused beyond the outlier gate) or, for
        NEW_LANDMARK, starts one."""
        if slot == NEW_LANDMARK:
            out.landmark_ids[i] = self._add_landmark(z)
            out.is_new[i] = True
            return
        nis = self._update(z, slot)
        if nis is None:
            return
        out.nis[i] = nis
        out.landmark_ids[i] = self.ids[slot]
        self.policy.observed(self.tracks, slot)

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        """Oracle associations: observation i belongs to true landmark truth_ids[i]; the first
        observation of a true landmark starts it, clutter (< 0) is ignored. No pruning here:
        with oracle associations there is nothing spurious to prune."""
        self.policy = KEEP_ALL   # oracle runs confirm and prune nothing (estimators/landmarks.py)
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        truth_ids = np.asarray(truth_ids, dtype=int)
        out = StepAssociations.none(len(z))
        for i in range(len(z)):
            t = int(truth_ids[i])
            if t < 0:
                continue
            lid = self.oracle.get(t)
            if lid is None:
                lid = self._add_landmark(z[i])
                self.oracle.add(t, lid)
                out.is_new[i] = True
            else:
                slot = int(np.flatnonzero(self.ids == lid)[0])
                nis = self._update(z[i], slot)
                if nis is None:      # a gross outlier: refused although its landmark is known
                    continue
                out.nis[i] = nis
            out.landmark_ids[i] = lid
        return out

    def estimate(self) -> Estimate:
        shown = self.policy.reported(self.tracks)   # tentative landmarks are not in the map
        return Estimate(self.pose.copy(), self.ekf.P[:POSE_DIM, :POSE_DIM].copy(),
                        self.ids[shown], self.landmark_means()[shown], self.landmark_covs()[shown])

    def finish(self) -> FinalEstimate:
        # A filter's final trajectory is its filtered history and its association sequence the
        # one it returned step by step: both as the runner recorded them (None here).
        shown = self.policy.reported(self.tracks)
        info: dict[str, Any] = {"association": self.criterion, "landmarks_started": self.next_id,
                                "landmarks_removed": self.removed,
                                "state_dim": int(self.ekf.dim_x)}
        if self.calib is not None:
            info["calibration"] = self.calib.report(self.ekf.x[POSE_DIM:self.r],
                                                    self.ekf.P[POSE_DIM:self.r, POSE_DIM:self.r])
        return FinalEstimate(
            None, None, self.ids[shown], self.landmark_means()[shown], self.landmark_covs()[shown],
            None, info=info)

    # --- internals -----------------------------------------------------------------------
    def _update(self, z: np.ndarray, slot: int) -> float | None:
        """filterpy's EKF update with landmark ``slot``; returns the NIS y^T S^-1 y, or None
        when the outlier gate refuses the update."""
        if np.isfinite(self.outlier_gate):
            dz, S = self.innovations(z, np.array([slot]))
            if float(mahalanobis_squared(dz, S)[0]) > self.outlier_gate:
                return None
        self.ekf.update(z, self.h_jacobian, self.hx, R=self.R, args=(slot,), hx_args=(slot,),
                        residual=measurement_residual)
        self.ekf.x[2] = wrap_angle(self.ekf.x[2])
        self._symmetrise()
        y = self.ekf.y
        return float(y @ self.ekf.SI @ y)

    def _add_landmark(self, z: np.ndarray) -> int:
        """Append landmark m = h^-1(pose, z) to the state; returns its new id.

        With Jx = d h^-1 / d(pose, c) (2, r) and Jz = d h^-1 / dz (2, 2)::

            P_mm = Jx P_rr Jx^T + Jz R Jz^T      (2, 2)
            P_m* = Jx P[:r, :]                  (2, n)   cross-covariance with the old state
        """
        x, P = self.ekf.x, self.ekf.P
        pose = x[:POSE_DIM]
        off = self.sensor.offset
        r = self.r
        if self.calib is None:
            m = inverse_measurement(pose, z, off)
            Jx = inverse_jacobian_pose(pose, z, off)
            Jz = inverse_jacobian_measurement(pose, z, off)
        else:
            m, Jpose, Jz, Jc = self.calib.inverse(pose, z, x[POSE_DIM:r])
            Jx = np.concatenate([Jpose, Jc], axis=-1)
        P_mx = Jx @ P[:r, :]
        P_mm = Jx @ P[:r, :r] @ Jx.T + Jz @ self.R @ Jz.T
        n = len(x)
        P_new = np.empty((n + 2, n + 2))
        P_new[:n, :n] = P
        P_new[n:, :n] = P_mx
        P_new[:n, n:] = P_mx.T
        P_new[n:, n:] = 0.5 * (P_mm + P_mm.T)
        self.ekf.set_state(np.concatenate([x, m]), P_new)
        lid = self.next_id
        self.next_id += 1
        self.ids = np.append(self.ids, lid)
        self.tracks = np.concatenate([self.tracks, self.policy.started(1)])
        return lid

    def _prune(self) -> None:
        """Remove landmarks whose existence counter fell below 0 (marginalise their rows/cols)."""
        drop = self.policy.removed(self.tracks)
        if not np.any(drop):
            return
        keep_slot = ~drop
        keep = np.concatenate([np.ones(self.r, dtype=bool), np.repeat(keep_slot, 2)])
        self.ekf.set_state(self.ekf.x[keep], self.ekf.P[np.ix_(keep, keep)])
        self.ids = self.ids[keep_slot]
        self.tracks = self.tracks[keep_slot]
        self.removed += int(drop.sum())

    def _symmetrise(self) -> None:
        self.ekf.P = 0.5 * (self.ekf.P + self.ekf.P.T)


__all__ = ["EKFSLAM", "SlamEKF"]
