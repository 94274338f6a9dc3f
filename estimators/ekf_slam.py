"""EKF-SLAM on filterpy: one Gaussian over robot pose and map, one sequence of associations.

State and covariance (M landmarks, n = 3 + 2 M)::

    x (n,)   = [x, y, theta, l1x, l1y, ..., lMx, lMy]     robot centre, then landmark positions
    P (n, n) = joint covariance (pose block P[:3, :3], landmark k at rows/cols 3 + 2k, 4 + 2k)

Prediction (filterpy ``predict``): x_pose <- g(x_pose, u), the shared motion model's ``move``
(heading wrapped); F (n, n) = blockdiag(G, I), G = dg/dpose (3, 3); Q (n, n) = V M V^T padded with
zeros, V = dg/du (3, k), M = control covariance (k, k). Landmarks do not move.

Correction (filterpy ``update``), one observation z = (range, bearing) at a time: H (2, n) is zero
except dh/dpose (2, 3) in columns 0-2 and dh/dlandmark (2, 2) in the landmark's two columns;
R = sensor.Q (2, 2); the residual wraps the bearing. The covariance update is filterpy's Joseph
form, P = (I - K H) P (I - K H)^T + K R K^T, which with the optimal gain equals the symmetric
rank-2 downdate P - G G^T, G = K L, S = L L^T (:meth:`SlamEKF.update_columns`), so that P stays
exactly symmetric. From 512 states on, a step's updates are applied one after the other in the
state and in the entries each of them reads, and to the whole of P together, by one BLAS syrk
of the n x 2m factor (:meth:`SlamEKF.flush`, also before new landmarks are added or old ones
removed): the same sum, one pass over the n x n matrix instead of one per update. P lives in a
buffer with room to grow: new landmarks write their rows, a removal moves the last landmarks
into the gaps (so the state's slots are not in the order of the ids).

Association (one single sequence), against the landmarks that existed at the start of the step,
with S = H P H^T + R (2, 2), which includes the pose uncertainty and the pose-landmark
correlation:

* ``assignment = "sequential"``: each observation scored and decided alone
  (:func:`estimators.association.choose_landmark`) and its update applied before the next one is
  scored (the IKG reference's order);
* ``assignment = "exclusive"``: the step's observations scored together against the step's
  prior and assigned under mutual exclusion (:func:`estimators.association.assign_exclusive`);
  an observation whose acceptable landmarks all went to others is dropped;
* ``association = "jcbb"``: joint compatibility branch and bound
  (:func:`estimators.jcbb.estimator_jcbb`, as the GTSAM smoother runs it) on the joint
  innovation of the step's pairings with the full joint covariance, seeded with the choice
  under mutual exclusion. ``jcbb_objective = "likelihood"`` (the default): the jointly
  compatible hypothesis of largest likelihood ratio against ``min_likelihood`` as the density of
  an observation of no mapped landmark; ``"pairings"``: the most pairings (Neira & Tardos). An
  observation that was individually compatible but left out of the joint hypothesis is dropped.

Candidates pass a conservative pre-gate first (``prefilter``, :meth:`EKFSLAM.pregate_distances`,
the smoother's too: ``estimators/association.py``): a lower bound of the squared distance from
the robot block and P's diagonal alone, against the largest squared distance the rule accepts,
so that the exact innovations are computed for the few landmarks near an observation and the
associations are the same as without it.

The chosen updates are then applied one after the other (each re-linearised at the current
state), and the step's observations paired with no landmark start new ones, appended to the
state together at the updated pose (see :meth:`EKFSLAM._add_landmarks`; in "sequential" mode
each one as its turn comes). Landmark management (existence counters, M-of-N confirmation)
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

import math
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from .association import (
    NEW_LANDMARK,
    assign_exclusive,
    chi2_gate,
    choose_landmark,
    pregate_distances,
    pregate_threshold,
)
from .base import Estimate, Estimator, FinalEstimate, StepAssociations
from .blas import syrk_lower
from .calibration import Calibration, calibration_of
from .jcbb import estimator_jcbb, pair_innovations
from .landmarks import KEEP_ALL, OracleLandmarks, policy_of
from .models import (
    MotionModel,
    gaussian_log_likelihood,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    mahalanobis_squared,
    measurement_residual,
    measurement_with_jacobians,
    wrap_angle,
)
from .params import EKFParams

POSE_DIM = 3
# SlamEKF keeps at most n / 8 pending columns of G (n the state size): each update reads all of
# them (n x m entries), and at that size they hold a quarter as many entries as P's lower
# triangle, which a flush passes over once. Under heavy clutter (hundreds of updates
# per step in a small map) the reads would otherwise cost more than the passes they save.
PENDING_COLUMNS_PER_STATE = 8
# Below this state size every update is applied at once: P's lower triangle (about 1 MB) stays
# in cache, where a pass per update costs less than reading the pending terms (measured on this
# machine: the crossover is at 400-600 states).
DEFER_MIN_STATE = 512
# Below this many landmarks every one is a candidate: the pre-gate's bound costs about as much
# per landmark as the exact innovation, and its fixed cost (some fifteen array operations) more
# than it saves (measured on this machine: the exact scores cost 60 us + 1.4 us per landmark,
# the bound 60 us + 0.65 us).
PREGATE_MIN_LANDMARKS = 64
# The covariance lives in the top-left n x n block of a larger buffer, with this much room over
# n in each direction when the buffer is (re)allocated: appending landmarks then writes their new
# rows only, O(n k), where a new n x n array per change pays page faults that cost more than the
# copy itself (at n = 3 800: 46 ms, against 7 for a lower-triangle copy into memory in use).
# With 1.12 the state grows by 12 % between two allocations (each one copy of the lower
# triangle); the price is memory, 1.25 n^2 entries (145 MB at n = 3 800).
CAPACITY_HEADROOM = 1.12
# Rows per band of a lower-triangle copy (:func:`_copy_lower`): bands this tall keep the copy's
# slices few (15 at n = 3 800) while the diagonal blocks copied whole stay small.
COPY_BAND = 256


def _sym_take(P: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """P[rows, cols] (broadcast index arrays) of a symmetric P read from its lower triangle
    only, which is current also while the upper one is stale (:class:`SlamEKF`)."""
    return P[np.maximum(rows, cols), np.minimum(rows, cols)]


def _copy_lower(dst: np.ndarray, src: np.ndarray) -> None:
    """dst[:n, :n] = src (n, n) on and below the diagonal (the bands' diagonal blocks whole),
    in bands of ``COPY_BAND`` rows: half the memory traffic of a full copy."""
    n = len(src)
    for i0 in range(0, n, COPY_BAND):
        i1 = min(n, i0 + COPY_BAND)
        dst[i0:i1, :i1] = src[i0:i1, :i1]


def _lower_columns(P: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """P[:, cols] (n, len(cols)) of a symmetric P read from its lower triangle only. Runs of
    consecutive columns (the robot block, a landmark's two) are read together: below the run,
    as row segments of the run's width, one cache line per row where a column alone costs one
    per entry."""
    cols = np.asarray(cols, dtype=int).tolist()
    n = len(P)
    out = np.empty((n, len(cols)))
    k0 = 0
    for k in range(1, len(cols) + 1):
        if k < len(cols) and cols[k] == cols[k - 1] + 1:
            continue
        c0, c1 = cols[k0], cols[k - 1] + 1                 # the run: columns c0 .. c1 - 1
        # rows below the run: P[i, c0:c1] lies in the lower triangle
        out[c1:, k0:k] = P[c1:, c0:c1]
        # rows above it: column c's entries are row c's, left of the diagonal
        out[:c0, k0:k] = P[c0:c1, :c0].T
        # the run's own diagonal block, from its lower triangle
        for i in range(c0, c1):
            out[i, k0:k0 + i - c0 + 1] = P[i, c0:i + 1]
            out[c0:i, k0 + i - c0] = P[i, c0:i]
        k0 = k
    return out


class SlamEKF(ExtendedKalmanFilter):
    """filterpy's ExtendedKalmanFilter with the motion model's g as the state transition and a
    state that grows and shrinks.

    x is kept as a flat (n,) vector (filterpy's update then works in (n,) throughout).

    The covariance is kept in the top-left n x n block ``_P`` of a buffer with room to grow
    (``CAPACITY_HEADROOM``): :meth:`append` writes the new rows only and :meth:`remove` moves
    the last entries into the removed ones' places, each O(n k) for k entries, never a copy of
    the n x n matrix. ``P`` is a property over ``_P`` and the pending updates (setting P, or
    :meth:`set_state`, copies the covariance given into a buffer of the filter's own and
    discards pending updates: flush first to keep them).

    Each update's covariance change is the rank-2 downdate -K S K^T = -G G^T, G = K L with
    S = L L^T (:meth:`update`); it is kept, not applied: the step's m updates read the entries
    they need (a few columns) from ``_P`` plus the pending columns of G, O(n m) each, and
    :meth:`flush` applies all of them in one BLAS syrk on ``_P``'s lower triangle (also
    mid-step, once the pending columns reach n / 8: PENDING_COLUMNS_PER_STATE; below
    DEFER_MIN_STATE states every update is applied at once). That is the same sum as m rank-2
    passes (the same numbers up to round-off), but one pass over the n x n matrix instead of m,
    at BLAS-3 speed. Only the lower triangle of ``_P`` is kept current (the prediction, the
    flush, :meth:`append` and :meth:`remove` write it); reading ``P`` flushes and mirrors the
    lower triangle into the upper one (once, however many updates came before), so every reader
    sees the full symmetric matrix. ``P`` is the filter's own memory, which the next steps
    change in place (and only in its lower triangle): copy it to keep it. :meth:`take` and
    :meth:`columns` read entries with neither.
    """

    @property
    def P_post(self) -> np.ndarray:
        """The posterior after the step's updates: P itself, mirrored (between a step's updates
        and the next prediction P is the posterior; a copy per update would cost an n x n pass
        each)."""
        return self.P

    @P_post.setter
    def P_post(self, value: np.ndarray) -> None:
        self.P = value

    @property
    def P(self) -> np.ndarray:
        self.flush()
        if self._stale:
            n = len(self._P)
            # the top-left n x n block of a larger strict upper-triangle mask is this size's:
            # one mask, grown by doubling, serves a state that grows every few steps
            if self._upper is None or len(self._upper) < n:
                self._upper = np.triu(np.ones((2 * n, 2 * n), dtype=bool), 1)
            np.copyto(self._P, self._P.T, where=self._upper[:n, :n])
            self._stale = False
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=float)
        n = len(value)
        if value.shape != (n, n):
            raise ValueError(f"P must be a square matrix, got shape {value.shape}")
        self._buffer = np.empty((n, n))
        self._buffer[:] = value
        self._P = self._buffer
        self._stale = False
        self._pending = 0
        if not hasattr(self, "_upper"):
            self._upper = None
            self._terms = np.zeros((0, 0))

    def _resize(self, n: int) -> None:
        """``_P`` becomes the top-left (n, n) block of the buffer (n larger or smaller than
        before), which is reallocated with ``CAPACITY_HEADROOM`` (the current lower triangle
        copied over) when it is too small; new entries are undefined."""
        old = self._P
        if len(self._buffer) < n:
            self._buffer = np.empty((int(CAPACITY_HEADROOM * n) + 1,) * 2)
            _copy_lower(self._buffer, old[:min(n, len(old)), :min(n, len(old))])
        self._P = self._buffer[:n, :n]
        self._resize_model(n)

    def append(self, x_new: np.ndarray, rows: np.ndarray, block: np.ndarray) -> None:
        """Append k entries x_new (k,) to the state, with P[n:, :n] = rows (k, n) and
        P[n:, n:] = block (k, k) (symmetric; its lower triangle is used): O(n k). Pending
        updates are flushed first."""
        self.flush()
        n, k = len(self.x), len(x_new)
        self._resize(n + k)
        self._P[n:, :n] = rows
        self._P[n:, n:] = block
        self._stale = True
        self.x = np.concatenate([self.x, np.asarray(x_new, dtype=float)])
        self.x_prior, self.x_post = self.x.copy(), self.x.copy()

    def remove(self, drop: np.ndarray) -> np.ndarray:
        """Remove the state entries ``drop`` (indices) and their rows and columns of P
        (marginalise them out). The kept entries past the new size move into the places of
        the removed ones before it, in order, so only their rows and columns are written,
        O(n k); returns ``order`` (n - k,), the old index of each new entry. Pending updates are
        flushed first."""
        self.flush()
        n = len(self.x)
        keep = np.ones(n, dtype=bool)
        keep[np.asarray(drop, dtype=int)] = False
        m = int(keep.sum())
        holes = np.flatnonzero(~keep[:m])
        movers = m + np.flatnonzero(keep[m:])
        order = np.arange(m)
        order[holes] = movers
        if len(holes):
            # new P[:, hole] = old P[order, mover]: every column read before any is written
            new = _lower_columns(self._P, movers)[order]
            P = self._P
            for j, b in enumerate(holes.tolist()):
                P[b, :b] = new[:b, j]
                P[b:m, b] = new[b:, j]
        self.x = self.x[order]
        self.x_prior, self.x_post = self.x.copy(), self.x.copy()
        self._resize(m)
        self._stale = True
        return order

    def take(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """P[rows, cols] for broadcast index arrays, the pending updates included, without
        flushing them or mirroring a stale upper triangle."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        out = _sym_take(self._P, rows, cols)
        if self._pending:
            G = self._terms[:self._pending, :len(self._P)].T
            out = out - np.einsum("...k,...k->...", G[rows], G[cols])
        return out

    def columns(self, cols: np.ndarray) -> np.ndarray:
        """P[:, cols] (n, len(cols)), the pending updates included: O(n (len(cols) + m))."""
        cols = np.asarray(cols)
        out = _lower_columns(self._P, cols)
        if self._pending:
            Gt = self._terms[:self._pending, :len(self._P)]
            out -= Gt.T @ Gt[:, cols]
        return out

    def diagonal_blocks(self, start: int, count: int) -> np.ndarray:
        """The (count, 2, 2) diagonal blocks of P at rows and columns start + 2 a,
        start + 2 a + 1, a = 0..count - 1, the pending updates included: O(count m), reading
        the pending columns once."""
        idx = start + 2 * np.arange(count)[:, None] + np.arange(2)
        out = _sym_take(self._P, idx[:, :, None], idx[:, None, :])
        if self._pending and count:
            Gl = self._terms[:self._pending, start:start + 2 * count].reshape(-1, count, 2)
            a, b = Gl[:, :, 0], Gl[:, :, 1]
            ab = np.einsum("ka,ka->a", a, b)
            out = out - np.stack([np.stack([np.einsum("ka,ka->a", a, a), ab], axis=-1),
                                  np.stack([ab, np.einsum("ka,ka->a", b, b)], axis=-1)],
                                 axis=-2)
        return out

    def flush(self) -> None:
        """Apply the pending updates to ``_P``'s lower triangle: P -= G G^T with the updates'
        G side by side, (n, m), one BLAS syrk in place (:func:`estimators.blas.syrk_lower`)."""
        if not self._pending:
            return
        syrk_lower(self._P, self._terms[:self._pending, :len(self._P)].T, alpha=-1.0)
        self._pending = 0
        self._stale = True

    def __init__(self, motion: MotionModel, x: np.ndarray, P: np.ndarray,
                 calibration: Calibration | None = None) -> None:
        x = np.asarray(x, dtype=float)
        super().__init__(dim_x=len(x), dim_z=2)
        self.motion = motion
        self.calibration = calibration
        self.set_state(x, P)

    def predict(self, u: Any = 0) -> None:
        """filterpy's prediction, P = F P F^T + Q, for an F that equals the identity outside the
        pose rows (landmarks do not move) and a Q that is zero outside the pose block, in place
        on the robot rows and columns only, with r the robot block (pose and calibration) and
        F3 = F[:3, :r]:

            F P:      rows 0-2 become F3 P[:r, :], the other rows stay
            F P F^T:  columns 0-2 become (F P)[:, :r] F3^T, the others stay  (3 r n)

        of F P only (F P)[:, :r] is formed, its rows 0-2 F3 P[:r, :r] (3 r r). O(n) where the
        dense product costs n^3 (after the flush of pending updates, O(n^2 m)); the same sums,
        so the same numbers up to round-off (tests/test_ekf_slam.py compares it with filterpy's
        own). Only the lower
        triangle is written (columns 0-2); the upper one is stale until P is read. The step's
        pending updates are flushed first. ``x_prior`` is a copy; ``P_prior`` is not kept
        (an n x n copy per step, which nothing reads)."""
        self.flush()
        self.predict_x(u)
        r = POSE_DIM + (0 if self.calibration is None else self.calibration.dim)
        F3 = self.F[:POSE_DIM, :r]
        # (F P)[:, :r]: rows 0-2 are F3 P[:r, :r], the other rows P's own (F leaves them)
        FP = self.columns(np.arange(r))
        FP[:POSE_DIM] = F3 @ FP[:r]
        left = FP @ F3.T                                            # (F P F^T)[:, :3]  (n, 3)
        left[:POSE_DIM] += self.Q[:POSE_DIM, :POSE_DIM]
        # F P F^T + Q differs from P only in rows and columns 0-2: in the lower triangle,
        # columns 0-2 of rows 3.. and the pose block
        P = self._P
        P[POSE_DIM:, :POSE_DIM] = left[POSE_DIM:]
        P[:POSE_DIM, :POSE_DIM] = 0.5 * (left[:POSE_DIM] + left[:POSE_DIM].T)
        self._stale = True
        self.x_prior = self.x.copy()

    def update(self, z: np.ndarray, HJacobian: Any, Hx: Any, R: np.ndarray | None = None,
               args: tuple = (), hx_args: tuple = (), residual: Any = np.subtract) -> None:
        """filterpy's EKF update, for an H (2, n) that is zero outside a few columns c: the
        columns found, then :meth:`update_columns`."""
        R = self.R if R is None else R
        H = HJacobian(self.x, *args)
        cols = np.flatnonzero(np.any(H != 0.0, axis=0))
        self.update_columns(z, cols, H[:, cols], Hx(self.x, *hx_args), R, residual)

    def update_columns(self, z: np.ndarray, cols: np.ndarray, Hc: np.ndarray,
                       z_hat: np.ndarray, R: np.ndarray, residual: Any = np.subtract) -> None:
        """filterpy's EKF update for H (2, n) zero outside the columns ``cols`` (the pose and
        one landmark), given as Hc = H[:, cols] (2, c), with z_hat = h(x) (2,):

            P H^T = P[:, c] H_c^T (n, 2),  S = H_c (P H^T)[c] + R,  K = P H^T S^-1
            P <- (I - K H) P (I - K H)^T + K R K^T
               = P - K S K^T = P - G G^T,   G = K L  (n, 2),  S = L L^T

        The second line is filterpy's Joseph form, which with the optimal K equals the third
        (in round-off the short form, so it does not keep Joseph's guard against an indefinite
        P); G is kept pending until :meth:`flush` (the class docstring). O(n m) per update
        with m pending columns (O(n^2) when it flushes) where filterpy's products cost n^3;
        the same numbers up to round-off (tests/test_ekf_slam.py compares it with filterpy's
        own update)."""
        PHT = self.columns(cols) @ Hc.T
        S = Hc @ PHT[cols] + R
        a, b, d = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
        self.S = np.array([[a, b], [b, d]])
        # S's inverse and Cholesky factor in closed form (2 x 2)
        det = a * d - b * b
        if not (a > 0.0 and det > 0.0):
            raise np.linalg.LinAlgError(f"innovation covariance S is not positive definite: {S}")
        self.SI = np.array([[d, -b], [-b, a]]) / det
        self.K = PHT @ self.SI
        self.y = residual(z, z_hat)
        self.x = self.x + self.K @ self.y
        root = math.sqrt(a)
        L = np.array([[root, 0.0], [b / root, math.sqrt(det / a)]])
        n, m = len(self._P), self._pending
        # G^T is kept by rows (2 m, n): an update writes two contiguous rows
        if self._terms.shape[1] < n or self._terms.shape[0] < m + 2:
            grown = np.zeros((max(16, 2 * (m + 2)), max(n, self._terms.shape[1])))
            grown[:m, :self._terms.shape[1]] = self._terms[:m]
            self._terms = grown
        self._terms[m:m + 2, :n] = L.T @ self.K.T
        self._pending = m + 2
        if n < DEFER_MIN_STATE or PENDING_COLUMNS_PER_STATE * self._pending >= n:
            self.flush()
        self._log_likelihood = self._likelihood = self._mahalanobis = None
        self.z = np.array(z, dtype=float)
        self.x_post = self.x.copy()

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

    def set_state(self, x: np.ndarray, P: np.ndarray, lower_only: bool = False) -> None:
        """Replace the state (n,) and covariance (n, n), with n free to differ from before;
        ``lower_only``: only P's lower triangle is given (the upper one is mirrored when P is
        read). P is copied into a buffer of the filter's own."""
        x = np.array(x, dtype=float).reshape(-1)
        n = len(x)
        if np.shape(P) != (n, n):
            raise ValueError(f"P must be ({n}, {n}) for a state of {n}, got {np.shape(P)}")
        self.x = x
        self.P = P
        self._stale = lower_only
        self.x_prior, self.x_post = x.copy(), x.copy()
        self._resize_model(n)

    def _resize_model(self, n: int) -> None:
        """THE one place where filterpy's size-dependent members are resized: filterpy fixes
        dim_x, the identity _I, F, Q, K and the prior / posterior copies at construction; all of
        them are rebuilt here for the new n. _I and F (identities) and Q (zero) are the top-left
        n x n blocks of buffers grown by doubling, so a state that grows every few steps does
        not allocate three n x n matrices each time; every prediction writes F's and Q's robot
        block, the same block at every size, and nothing writes the rest. K and the posterior
        copy are outputs that update overwrites; ``P_prior`` is not kept (:meth:`predict`)."""
        self.dim_x = n
        if getattr(self, "_identity", None) is None or len(self._identity) < n:
            size = max(2 * n, 8)
            self._identity = np.eye(size)
            self._f_buffer = np.eye(size)
            self._q_buffer = np.zeros((size, size))
        self._I = self._identity[:n, :n]
        self.F = self._f_buffer[:n, :n]
        self.Q = self._q_buffer[:n, :n]
        self.K = np.zeros((n, self.dim_z))
        self.P_prior = None


class EKFSLAM(Estimator):
    """EKF-SLAM with maximum-likelihood (or Mahalanobis-gated) association, one hypothesis.

    Parameters used: motion, sensor, start_pose, start_cov, association, min_likelihood,
    assignment, gate_probability, existence_counters, track_confirmation, outlier_probability,
    jcbb_max_nodes, jcbb_objective, jcbb_order, calibrate, calibration_sigmas, prefilter
    (:class:`estimators.params.EKFParams`).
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
        return self.ekf.diagonal_blocks(self.r, self.num_landmarks)

    # --- measurement model on the full state (filterpy's HJacobian and Hx) -----------------
    def measurement_blocks(self, x: np.ndarray, lm: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h (..., 2), H_r (..., 2, r) = dh / d(pose, c) and H_m (..., 2, 2) = dh / dm of the
        landmarks ``lm`` (..., 2), with the state x's calibration if it has one."""
        pose = x[:POSE_DIM]
        off = self.sensor.offset
        if self.calib is None:
            return measurement_with_jacobians(pose, lm, off)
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
        x, take = self.ekf.x, self.ekf.take
        r = self.r
        lm = self.landmark_means()[slots]
        z_hat, Hp, Hl = self.measurement_blocks(x, lm)           # (K, 2), (K, 2, r), (K, 2, 2)
        idx = r + 2 * np.asarray(slots)[:, None] + np.arange(2)  # (K, 2)
        ar = np.arange(r)
        P_rr = take(ar[:, None], ar[None, :])                    # (r, r)
        P_pl = take(ar[None, :, None], idx[:, None, :])          # (K, r, 2) robot-landmark
        P_ll = take(idx[:, :, None], idx[:, None, :])            # (K, 2, 2)
        cross = Hp @ P_pl @ np.swapaxes(Hl, -1, -2)
        S = (Hp @ P_rr @ np.swapaxes(Hp, -1, -2) + cross
             + np.swapaxes(cross, -1, -2) + Hl @ P_ll @ np.swapaxes(Hl, -1, -2) + self.R)
        dz = measurement_residual(np.asarray(z)[..., None, :], z_hat)
        return dz, S

    def pregate_distances(self, z: np.ndarray, slots: np.ndarray,
                          blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                          ) -> np.ndarray:
        """Lower bounds (n, K) of dz^T S^-1 dz of observations z (n, 2) against the landmarks
        in ``slots`` (K,): the shared pre-gate (:func:`estimators.association.pregate_distances`)
        with the robot block P_rr and, for each landmark's P_mm, t I, t the trace of its block
        of the stored diagonal (at least P_mm's largest eigenvalue: pending updates only lower
        the diagonal). It skips what makes :meth:`innovations` cost most per landmark, the
        robot-landmark blocks and the landmarks' off-diagonal entries. ``blocks``: the
        landmarks' :meth:`measurement_blocks` at the current state, when already at hand."""
        x, r = self.ekf.x, self.r
        slots = np.asarray(slots)
        if blocks is None:
            blocks = self.measurement_blocks(x, self.landmark_means()[slots])
        z_hat, Hr, Hm = blocks
        ar = np.arange(r)
        P_rr = self.ekf.take(ar[:, None], ar[None, :])
        diagonal = np.diagonal(self.ekf._P)
        t = diagonal[r + 2 * slots] + diagonal[r + 2 * slots + 1]
        return pregate_distances(z, z_hat, Hr, P_rr, Hm, t[:, None, None] * np.eye(2), self.R)

    def _prefiltered(self, z: np.ndarray, slots: np.ndarray, count: np.ndarray | None = None,
                     blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                     ) -> np.ndarray:
        """The landmarks of ``slots`` that some observation of z (n, 2) may be paired with:
        those whose pre-gate bound (:meth:`pregate_distances`, given ``blocks``) is within the
        rule's largest acceptable squared distance for some observation (all of them without
        ``prefilter`` or below ``PREGATE_MIN_LANDMARKS``). ``count`` (n,), if given, receives
        each observation's number of candidates."""
        if (not self.params.prefilter or len(slots) < PREGATE_MIN_LANDMARKS
                or len(z) == 0):
            if count is not None:
                count[:] = len(slots)
            return slots
        # the rule is read now: the JCBB diagnostic swaps rules on one estimator
        threshold = pregate_threshold(self.criterion, self.params.min_likelihood, self.R,
                                      self.gate)
        passed = self.pregate_distances(z, slots, blocks) <= threshold
        if count is not None:
            count[:] = passed.sum(axis=1)
        return slots[np.any(passed, axis=0)]

    # --- the estimator interface ---------------------------------------------------------
    def predict(self, control: np.ndarray) -> None:
        control = np.asarray(control, dtype=float)
        motion = self.params.motion
        pose = self.pose.copy()
        # F stays the identity and Q zero outside the robot block: they are views of buffers
        # shared by every state size (set_state), so nothing may write them outside that block;
        # only that block is written, so a step costs O(n), not O(n^2)
        F, Q = self.ekf.F, self.ekf.Q
        if self.calib is None:
            F[:POSE_DIM, :POSE_DIM] = motion.jacobian_state(pose, control)
            V = motion.jacobian_control(pose, control)
        else:
            G, V, C = self.calib.motion_jacobians(pose, control, self.ekf.x[POSE_DIM:self.r])
            F[:POSE_DIM, :POSE_DIM] = G
            F[:POSE_DIM, POSE_DIM:self.r] = C
        Q[:POSE_DIM, :POSE_DIM] = V @ motion.control_covariance(control) @ V.T
        self.ekf.predict(u=control)

    def correct(self, z: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        n = len(z)
        out = StepAssociations.none(n)
        out.extras["candidates"] = np.zeros(n)
        # Diagnostics: the best candidate's log-likelihood and squared Mahalanobis distance, to
        # see how close true matches come to the threshold as S grows with the pose uncertainty.
        best_ll, best_d2 = np.full(n, np.nan), np.full(n, np.nan)
        candidates = np.arange(self.num_landmarks)   # the landmarks at the start of the step
        sequential = self.params.assignment == "sequential" and self.criterion != "jcbb"
        # every landmark's h and Jacobians at the step's prior: the visibility's and the joint
        # choice's pre-gate (the sequential one scores each observation at its own state)
        blocks = None
        if len(candidates) and (self.policy.needs_visibility or (
                self.params.prefilter and not sequential
                and len(candidates) >= PREGATE_MIN_LANDMARKS)):
            blocks = self.measurement_blocks(self.ekf.x, self.landmark_means())
        if self.policy.needs_visibility and len(candidates):
            self.policy.expected(self.tracks, self.sensor.in_field_of_view(blocks[0]))
        if sequential:
            for i in range(n):
                choice = NEW_LANDMARK
                near = self._prefiltered(z[i:i + 1], candidates)
                out.extras["candidates"][i] = len(near)
                if len(near):
                    dz, S = self.innovations(z[i], near)
                    ll, d2 = gaussian_log_likelihood(dz, S), mahalanobis_squared(dz, S)
                    best_ll[i], best_d2[i] = ll.max(), d2.min()
                    choice = int(choose_landmark(ll, d2, self.criterion,
                                                 self.params.min_likelihood, self.gate))
                self._apply(z[i], i, NEW_LANDMARK if choice < 0 else int(near[choice]), out)
        else:
            slots, dropped = self._joint_choice(z, candidates, best_ll, best_d2, out, blocks)
            for i in np.flatnonzero(~dropped & (slots != NEW_LANDMARK)):
                self._apply(z[i], int(i), int(slots[i]), out)
            new = np.flatnonzero(~dropped & (slots == NEW_LANDMARK))
            out.landmark_ids[new] = self._add_landmarks(z[new])
            out.is_new[new] = True
        self._prune()
        out.extras.update(best_log_likelihood=best_ll, best_mahalanobis2=best_d2)
        return out

    def _joint_choice(self, z: np.ndarray, candidates: np.ndarray, best_ll: np.ndarray,
                      best_d2: np.ndarray, out: StepAssociations,
                      blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The step's observations decided together against the step's prior: the state slot of
        each (NEW_LANDMARK: start one) and whether it is dropped (module docstring); ``blocks``:
        the candidates' :meth:`measurement_blocks`, when at hand."""
        n = len(z)
        slots = np.full(n, NEW_LANDMARK, dtype=int)
        dropped = np.zeros(n, dtype=bool)
        candidates = self._prefiltered(z, candidates, out.extras["candidates"], blocks)
        if n == 0 or len(candidates) == 0:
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
            result = estimator_jcbb(nu, H, self.ekf.take(idx[:, None], idx[None, :]), self.R,
                                    self.params, ll, d2, self.gate, self.r)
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
        pose = np.arange(POSE_DIM)
        return Estimate(self.pose.copy(), self.ekf.take(pose[:, None], pose[None, :]),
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
        # h and H's nonzero columns (the robot block and the landmark's two) at the prior from
        # one evaluation of the model, where filterpy asks for h and the whole H separately
        x = self.ekf.x
        j = self.r + 2 * slot
        z_hat, Hr, Hm = self.measurement_blocks(x, x[j:j + 2])
        cols = np.array([*range(self.r), j, j + 1])
        self.ekf.update_columns(z, cols, np.concatenate([Hr, Hm], axis=1), z_hat, self.R,
                                measurement_residual)
        self.ekf.x[2] = wrap_angle(self.ekf.x[2])
        y = self.ekf.y
        return float(y @ self.ekf.SI @ y)

    def _add_landmark(self, z: np.ndarray) -> int:
        """Append landmark m = h^-1(pose, z) to the state; returns its new id."""
        return int(self._add_landmarks(np.asarray(z, dtype=float).reshape(1, 2))[0])

    def _add_landmarks(self, z: np.ndarray) -> np.ndarray:
        """Append landmarks m_a = h^-1(pose, z_a), a = 1..k, for the observations z (k, 2) to
        the state, all at the current pose; returns their new ids (k,).

        With Jx_a = d h^-1 / d(pose, c) (2, r) and Jz_a = d h^-1 / dz (2, 2) of observation a::

            P_ab = Jx_a P_rr Jx_b^T + [a == b] Jz_a R Jz_a^T      (2, 2)
            P_a* = Jx_a P[:r, :]                                  (2, n)   with the old state

        the covariance that adding them one after the other gives (the new landmarks are
        correlated through the pose), written as P's new rows in one append
        (:meth:`SlamEKF.append`, O(n k); the upper triangle is mirrored when P is next read).
        """
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        k = len(z)
        if k == 0:
            return np.zeros(0, dtype=int)
        x = self.ekf.x
        pose = x[:POSE_DIM]
        off = self.sensor.offset
        r = self.r
        if self.calib is None:
            m = inverse_measurement(pose, z, off)                          # (k, 2)
            Jx = inverse_jacobian_pose(pose, z, off)                       # (k, 2, 3)
            Jz = inverse_jacobian_measurement(pose, z, off)                # (k, 2, 2)
        else:
            parts = [self.calib.inverse(pose, za, x[POSE_DIM:r]) for za in z]
            m = np.stack([q[0] for q in parts])
            Jx = np.stack([np.concatenate([q[1], q[3]], axis=-1) for q in parts])
            Jz = np.stack([q[2] for q in parts])
        Jx = Jx.reshape(2 * k, r)
        P_rx = self.ekf.columns(np.arange(r)).T                            # P[:r, :] (r, n)
        P_mx = Jx @ P_rx                                                   # (2k, n)
        P_mm = Jx @ P_rx[:, :r] @ Jx.T                                     # (2k, 2k)
        for a in range(k):
            blk = slice(2 * a, 2 * a + 2)
            P_mm[blk, blk] += Jz[a] @ self.R @ Jz[a].T
        self.ekf.append(np.asarray(m).reshape(-1), P_mx, 0.5 * (P_mm + P_mm.T))
        lids = self.next_id + np.arange(k)
        self.next_id += k
        self.ids = np.append(self.ids, lids)
        self.tracks = np.concatenate([self.tracks, self.policy.started(k)])
        return lids

    def _prune(self) -> None:
        """Remove landmarks whose existence counter fell below 0 (marginalise their rows/cols).
        The last landmarks take the removed ones' slots (:meth:`SlamEKF.remove`), so the slots
        are not in the order of the ids."""
        drop = np.flatnonzero(self.policy.removed(self.tracks))
        if not len(drop):
            return
        order = self.ekf.remove(self.r + (2 * drop[:, None] + np.arange(2)).ravel())
        slots = (order[self.r::2] - self.r) // 2
        self.ids = self.ids[slots]
        self.tracks = self.tracks[slots]
        self.removed += len(drop)


__all__ = ["EKFSLAM", "SlamEKF"]
