"""GTSAM full-SLAM smoother: iSAM2 online, batch Levenberg-Marquardt at the end, its own
maximum-likelihood data association.

Graph (plain statements, as in GTSAM's PlanarSLAMExample)::

    X(0)            start pose, PriorFactorPose2 from params.start_pose / start_cov
    X(k), k = 1..T  the pose after step k-1's control (one per step)
    L(j)            landmark j (Point2), j the estimator's stable landmark id
    BetweenFactorPose2(X(k-1), X(k))        odometry of step k-1
    BearingRangeFactor2D(X(k), L(j))        observation of step k-1 (error [bearing, range])

and with ``calibrate`` (section "Self-calibration" below) C(0), the calibration (Vector (p,)),
with the calibrated odometry and observation factors in place of the two above.

Sensor offset, exactly (option (a) of issue 5): the pose variables are **sensor poses**
S = X * M, with X the robot-centre pose and M = Pose2(offset, 0, 0) the fixed mounting, so that
GTSAM's own bearing-range factor (which measures from the pose's origin along its heading) is
the shared measurement model with the offset. The odometry of the robot centre, dX, becomes
dS = M^-1 dX M for the sensor, and its covariance is mapped with the adjoint of M^-1. Poses are
converted back to robot centres in :meth:`estimate` and :meth:`finish`.

Frames of the covariances. GTSAM expresses a Pose2's uncertainty (marginals, noise of a
BetweenFactorPose2) in the pose's own tangent space: P Exp(xi), xi = (x_body, y_body, theta)
(3,); the shared models use world-frame perturbations (x, y, theta) + delta. To first order
``delta = W(theta) xi`` with ``W(theta) = blockdiag(R(theta), 1)`` (:func:`body_to_world`). The
odometry noise (3, 3) in the Between factor's frame (the measured increment's tangent space) is
``J M J^T`` with ``J = Ad(M^-1) W(dtheta)^T V`` (:func:`odometry_jacobian`), V = dg/du (3, k) of
the motion model at the zero pose and M(u) (k, k) its control covariance, plus a small floor.

Odometry floor. The differential-drive covariance V M V^T has rank 2 (two wheel controls for
three pose dimensions) and is zero for a step without ticks (76 such steps in the Lego log):
a singular Between noise makes the system indeterminate. ``diag(f_xy^2, f_xy^2, f_th^2)`` is
added with f_xy = ODOMETRY_FLOOR * sigma_range, f_th = ODOMETRY_FLOOR * sigma_bearing (sensor
sigmas so that the floor means the same in any length unit; 0.2 mm and 0.015 deg for the Lego
robot); ``odometry_floor = (f_xy, f_th)`` sets it in absolute units. Much smaller
floors make the odometry covariance so ill-conditioned that GTSAM reports an indeterminate
system. The start-pose prior gets the same floor (so that a zero start covariance works).

Association (per step, one iSAM2 update per step). ``predict`` only stores the odometry. In
``correct``: the new pose is predicted as the current iSAM2 estimate of the last pose composed
with the odometry mean (this is also its initial value), and its joint covariance with the
candidate landmarks is the iSAM2 joint marginal of (last pose, landmarks)
(``ISAM2.jointMarginalCovariance``) pushed through the odometry factor -- the joint marginal that
iSAM2 would report after adding the odometry factor alone, without a second update. For each
observation z and candidate landmark m, with H = [dh/dpose, dh/dm] (2, 5) of the shared model at
the predicted sensor pose (offset 0) and Sigma (5, 5) the world-frame joint covariance::

    S = H Sigma H^T + Q   (2, 2),   dz = z - h(pose, m) (bearing wrapped)

and the step's rule decides, with EKF-SLAM's semantics:

* ``assignment = "sequential"``: :func:`estimators.association.choose_landmark` for each
  observation alone: most likely above ``min_likelihood`` ("likelihood") or nearest inside the
  chi-square gate ("mahalanobis"); two observations may take one landmark;
* ``assignment = "exclusive"`` (the default): the step's observations together on the same
  (n, C) scores, :func:`estimators.association.assign_exclusive` (no landmark taken twice);
  a *displaced* observation (its acceptable landmarks all went to others) is dropped;
* ``association = "jcbb"``: :func:`estimators.jcbb.estimator_jcbb`, as EKF-SLAM runs it
  (seeded with the choice under mutual exclusion), with nu, H of the shared model
  (:func:`estimators.jcbb.pair_innovations`) and P = Sigma (3 + 2C, 3 + 2C), the world-frame
  joint covariance of (new pose, candidates) built from the same propagated joint marginal
  (pose rows and columns rotated by W), with the objective ``jcbb_objective``: "likelihood"
  (the default; ``min_likelihood`` the density of an observation of no candidate) or
  "pairings" (estimators/jcbb.py), deciding the observations in the order ``jcbb_order``;
  displaced or jointly incompatible observations are dropped.

An observation paired with no landmark and not dropped starts a new one at h^-1(pose, z).
``outlier_probability`` refuses a pairing whose NIS dz^T S^-1 dz exceeds that chi-square(2)
quantile (dropped: no factor, no new landmark), also in ``correct_known``. Candidates are the
landmarks that existed (and were not pruned) at the step's start. Before the joint marginal, a
cheap conservative pre-gate uses the marginals cached after the previous update:
``S_bound = 2 (Hx Px Hx^T + Hm Pm Hm^T) + Q >= S`` (the cross-covariance can at most double the
blocks), so ``dz^T S_bound^-1 dz <= dz^T S^-1 dz`` and no landmark that could pass the final rule
is dropped (for "likelihood" the bound uses det S >= det Q). ``prefilter = false``
turns it off. The cached landmark marginals cost no extra marginal computation: a new
landmark's is that of its first observation, Jx Px Jx^T + Jz Q Jz^T (Jx, Jz the Jacobians of
h^-1 at the new pose, Px that pose's marginal: exact to first order, since one observation
tells nothing about the pose; with several observations of it in its first step, that of the
first, larger than the true one), and a candidate's is refreshed from the joint marginal its
step computes anyway, before the step's update. Every other landmark keeps the marginal of its
last refresh, no smaller than the current one (information only accumulates, exactly for a
fixed linearisation), so the bound stays conservative
and a step's marginals are the newest pose's and the one joint marginal of its candidates,
whatever the number of landmarks it observes. (Many separate marginals would each pay for the
Bayes tree's root clique, which holds every landmark the newest pose sees: under heavy clutter
hundreds.) Every iSAM2 update constrains the newest pose (and the calibration) to be eliminated
last, so the newest pose's marginal is the last block of the root's conditional, nearly free,
where otherwise it would cost a partial inverse of the root clique. Each step's update also
constrains the landmarks that the step re-observed (up to ``ROOT_LANDMARKS``) to be eliminated
just before the pose, into the root: they are most of the next step's candidates, and their
joint marginal with the pose then comes from the root too. The landmarks near the step's
observations (squared pre-gate bound within ``ROOT_NEAR`` thresholds), which the next step will
likely score though this one did not re-observe them, join them there while ``ROOT_SIZE``
leaves room (re-eliminated on request, ``extraReelimKeys``). The order changes the cost of
elimination and recovery, not the solution beyond round-off. ``estimate`` reports these:
for a landmark observed in the step, the marginal before the step's update, an upper bound
(``finish`` computes the final ones).

Revision (``revise = true``): after every ``revise_every`` steps of ``correct`` and once in
``finish`` before the batch solve, past associations are re-evaluated against the smoothed
estimate (iSAM2's, with ``gtsam.Marginals`` of the accepted graph), in rounds:

(a) merge: two candidate landmarks a, b never associated in the same step (mutual exclusion)
    whose difference d = l_a - l_b passes d^T S^-1 d <= chi2(2, ``merge_probability``) with
    S = P_aa + P_bb - P_ab - P_ba (2, 2) from their joint marginal. Joint marginals are taken
    only for pairs that pass the bound S <= 2 (P_aa + P_bb) (found with a k-d tree); each
    landmark takes part in one merge per round, the most similar pairs first; the survivor is
    the better observed (then the older) and the merged id reads as the survivor's everywhere;
(b) move: an observation of a candidate landmark that its landmark no longer explains (squared
    distance beyond the gate ``gate_probability``, with S = Hx Px Hx^T + Hm Pm Hm^T + Q from
    the smoothed marginals of its pose and the landmark) is assigned, under mutual exclusion
    within its step, to the best landmark inside the gate that the step's other observations
    leave free (hysteresis: an observation inside its own landmark's gate stays, so that a
    revision does not undo the step's joint decision);
(c) drop: such an observation that no landmark takes and whose own landmark is beyond the
    outlier gate (``outlier_probability``; never without it) loses its factor.

Observations dropped online and those of pruned landmarks are left alone (displaced ones were
ambiguous, and a pruned landmark's were outside every gate: most likely clutter). A round that
changes something rebuilds the graph (prior, odometry, one factor per revised association),
re-optimises it by Levenberg-Marquardt (at most REVISION_ITERATIONS iterations) and loads the
result into a fresh iSAM2; rounds repeat to a fixed point, at most ``max_revision_rounds``. A
landmark left without observations leaves the graph. The policy state follows the moved
associations (hits and counter). ``FinalEstimate.associations`` is the revised sequence;
``info["merged_landmarks"]`` counts merges, ``info["revised_associations"]`` the observations
whose final landmark differs from the one ``correct`` returned (merged ids read as the
survivor), ``info["revisions"]`` the revisions run. Oracle runs are never revised.

Final re-association (``reassociate = true``): in ``finish``, after any revision and before the
batch solve, every observation is associated again against the smoothed estimate, in rounds
(hard expectation-maximisation over the associations, no landmark started; the set of reported
landmarks can only shrink):

(a) from iSAM2's estimate, each observation's squared distance dz^T Q^-1 dz to each *reported*
    landmark, seen from its step's smoothed pose (with a calibration, the calibrated h_c at the
    estimated c). Tentative and pruned landmarks are no candidates: their observations go to a
    reported landmark or to none. A landmark left without observations leaves the graph, and
    one whose hits fall below the confirmation's k is tentative again (the landmark policy's
    state follows the moved associations, as in a revision);
(b) a step's observations assigned under mutual exclusion
    (:func:`estimators.association.assign_exclusive`, Mahalanobis, the gate chi2(2,
    ``reassociate_probability``); None: no chi-square gate); one left without a landmark is
    dropped. The gate is also bounded by the penalised objective's price of a drop
    (``estimators/map_objective.py``, :func:`drop_price` at the round's drops, as a squared
    distance by :func:`loss_bound` with the robust kernel): an observation goes to a landmark
    only where its factor costs the objective less than leaving it as a false detection does.
    Under heavy clutter drops are cheap and the bound is the tighter; where the log has few
    false detections a drop costs about 10 and a Huber factor reaches that far beyond the gate
    (MRCLAM: d^2 about 65 against the gate's 18.4), so the gate decides. The round's drops
    stand for the pass's own (a fixed point of the rounds has the drops its bound implies);
    where clutter is so dense that a drop costs nothing, the chi-square gate alone decides.
    Observations dropped online take part (the smoothed estimate may now explain them); those
    at zero range and those of steps GTSAM refused do not;
(c) a round that changes an association rebuilds the graph and re-optimises it, as a revision
    round does; rounds repeat to a fixed point, at most ``max_reassociation_rounds``.

The distance uses Q alone, not the smoothed marginals: the question is which landmark explains
an observation at the estimate, and the marginals' S would widen the gates of the least certain
landmarks (duplicates seen a few times) and draw observations to them.
``info["reassociation_rounds"]`` counts the rounds that changed something;
``revised_associations`` counts the observations whose final landmark differs from the one
``correct`` returned, whichever revision or round changed it. The cached estimate follows the
new graph once, after the last round (a failure there is recorded, and the batch solve still
runs). Oracle runs are never re-associated.

Map search (``map_search = true``): in ``finish``, after the final re-association, the map is
searched under the penalised objective J (``estimators/map_objective.py``: the batch error, the
dropped observations priced as false detections, ln N per landmark, the detection events),
which is what the association rules cannot weigh one step at a time: whether the map holds the
right landmarks. From the current fixed point, each round scores the moves
(``estimators/map_search.py``):

* birth: the largest group of dropped observations within BIRTH_RADIUS range sigmas of one of
  them (one per step, at least MAP_MIN_OBSERVATIONS) starts a landmark at their mean;
* split: a landmark's observations, as points from their smoothed poses, in two groups by
  two-means (each of at least MAP_MIN_OBSERVATIONS) become two landmarks;
* removal: a landmark with another within REMOVAL_RADIUS range sigmas leaves the candidates;

(the birth, and at most MAP_MOVES_PER_KIND splits, those that explain most of their points'
spread, and as many removals, the nearest pairs first), each followed by at most MAP_TRIAL_ROUNDS
rounds of (re-associate every observation with the candidates as in the final re-association (a),
(b); re-optimise by Levenberg-Marquardt, at most REVISION_ITERATIONS iterations) and scored by J.
The move of lowest J is settled to a fixed point (at most ``max_reassociation_rounds`` rounds) and
kept when its J is below the current one; the search stops when that move does not lower J, or
after ``max_map_moves`` moves, and the graph is rebuilt from the last fixed point. The search
needs ``reassociate`` (its start is the final re-association's fixed point, and its moves are
settled the same way). A removed landmark is left without observations and leaves the graph
(gone); a new one is a landmark like the others (reported once the landmark policy confirms it; J
counts every landmark holding observations). A round costs up to MAP_TRIAL_ROUNDS (2
MAP_MOVES_PER_KIND + 1) + ``max_reassociation_rounds`` re-optimisations of the whole graph: on
MRCLAM the search takes 50-150 s. A move whose re-optimisation fails is not scored, and a failure
while settling the best one ends the search there (both recorded in ``info["failures"]``); if the
graph cannot be rebuilt at the end, the graph from before the search stays and no move counts.
``info["map_search"]`` has the moves kept (births, splits, removals), J before and after and the
time; the metrics ``born_landmarks``, ``split_landmarks``, ``removed_landmarks`` count those
moves. Oracle runs never search.

Loop closure by map matching (``loop_closure = true``): after every ``loop_closure_every``
steps of ``correct`` and once in ``finish`` (before any revision), the landmarks first observed
(as the associations stand, revisions included) in the last ``loop_closure_window`` steps
(young) are matched against the older ones (:func:`estimators.map_matching.match_maps`, on the
cached means) under one rigid motion T, with the tolerance ``loop_closure_tolerance`` sensor
range sigmas, hypotheses built on young pairs at least LOOP_SEPARATION tolerances apart, no
landmark moved further than ``loop_closure_shift``, and no young landmark paired with an old one
seen in the same step; the young set is the LOOP_YOUNG_MAX newest at most, and the old set those
within reach (``loop_closure_shift`` plus the tolerance) of a young one, which bounds the
search's cost. A match of at least ``loop_closure_matches`` pairs whose expected number of
chance matches (``false_alarms``, :mod:`estimators.map_matching`) is at most
``loop_closure_false_alarms`` merges each young landmark into its partner (every association of
it reads as the partner's, as a revision's merge) and rebuilds and re-optimises the graph,
starting Levenberg-Marquardt from the match: the poses from the first merged landmark's first
observation on (the return) and the unmerged young landmarks first observed since then moved by
T. Why: coming back to a place mapped long ago, the drifted pose puts no old landmark inside a
gate, so each re-observed one starts again; one duplicate cannot be told from a new landmark,
but several keep their old constellation, displaced by the drift. ``info["loop_closures"]``
counts the matches applied; their merges count in ``merged_landmarks``. Oracle runs never close
loops.

Landmark management is the shared policy of ``estimators/landmarks.py`` (existence counters,
M-of-N confirmation). A smoother cannot cheaply delete a variable, so a landmark the policy drops
stays in the graph with its factors but is *pruned*: no longer a candidate, never reported in a
map; a tentative landmark is a candidate but not reported. Oracle runs (``correct_known``) do
not prune.

Robust kernel: params.robust_kernel (in sigmas of the whitened error) wraps the observation
noise in a Huber m-estimator.

Self-calibration (``calibrate``; the parameters, priors and calibrated models are
``estimators/calibration.py``'s, the factors ``estimators/gtsam_calibration.py``'s). The
calibration c (p,) is one more variable, C(0), with its prior N(c0, diag(sigma^2)) as a
PriorFactorVector beside the start prior. Every odometry factor is the calibrated one on
(X(k-1), X(k), C(0)) over the step's logged controls (several when ``predict`` came more than
once), every observation factor the calibrated range-bearing factor on (X(k), L(j), C(0))
(error (range, bearing), the robust kernel as configured): iSAM2 estimates c online with the
path and the map, and the batch solve at the end with everything. The new pose is predicted
(and initialised) by the calibrated motion with the current estimate of c,
x_k = g(x_{k-1}, a(u, c)), a new landmark starts at h_c^-1(x_k, z, c). Association uses the
calibrated model h_c throughout, on the robot block r = (robot-centre pose, c) (3 + p): the
joint covariance of (x_k, c, candidates) (world frame) is iSAM2's joint marginal of (X(k-1),
C(0), candidates) carried through [[G, C_c], [0, I]] (G = dg/dx, C_c = dg/dc, X(k-1)'s tangent
mapped to the robot centre's world frame first) plus the odometry noise, and
H = [dh_c/dx, dh_c/dc, dh_c/dm]. So S, JCBB's P (on the state of
:meth:`estimators.calibration.Calibration.pair_innovations`), the outlier gate, the pre-gate
(its robot block is the exact joint of the newest pose and c cached after each update, so the
factor-2 bound above holds as it is) and the revision's moves (the smoothed joint of a pose and
c) all include c's uncertainty, and so do the cached landmark marginals (a new landmark's
from h_c^-1 on the joint of its pose and c). iSAM2 relinearises C(0) past
``relinearize_threshold`` times its prior sigmas, which for the offsets are the sensor sigmas of
the pose and landmark thresholds.
``finish`` reports ``info["calibration"] = {name: {"estimate", "sigma", "nominal"}}`` (EKF-SLAM's
shape) from the batch solution and its marginal covariance of C(0). Without ``calibrate`` the
graph holds GTSAM's own factors only, as described above.

Failures. An update Cholesky cannot factor (a pivot lost to round-off on an ill-conditioned
log, such as Victoria Park's long chains of tight headings under loose positions) is redone
with QR on a fresh iSAM2 over every accepted factor, and the run keeps QR
(``info["factorization"]``); so is a marginal Cholesky cannot take, after an update or after a
revision, a re-association round or the map search has rebuilt the graph (a re-optimisation
can put a landmark next to a pose that observes it, where the bearing is undefined: seen on
`arena` at twice the assumed noise), and so are the batch marginals (:class:`Marginals`; seen
on `arena` under injected clutter; ``info["marginals_factorization"]`` says which
answered). An observation at zero range is dropped before it reaches the graph
(:meth:`GtsamSmoother._degenerate`): QR would accept the indeterminate landmark it starts.
Other GTSAM errors (RuntimeError from an indeterminate system, etc.) are caught and
recorded with the step in ``info["failures"]``. A failed update is retried without that step's
observation factors on a rebuilt iSAM2; if that fails too the run continues by dead reckoning
and ``finish`` reports ``status = "failed at step k: ..."``. A failed batch solve falls back to
the iSAM2 estimate with a status saying so.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from .association import (
    NEW_LANDMARK,
    assign_exclusive,
    chi2_gate,
    choose_landmark,
    pregate_distances,
    pregate_threshold,
)
from .base import NO_LANDMARK, Estimate, Estimator, FinalEstimate, StepAssociations
from .calibration import calibration_of
from .gtsam_calibration import CALIBRATION_KEY, odometry_covariance, predict_chain
from .gtsam_calibration import observation_factor as calibrated_observation_factor
from .gtsam_calibration import odometry_factor as calibrated_odometry_factor
from .gtsam_frames import (
    ODOMETRY_FLOOR,
    body_to_world,
    mount,
    robot_pose,
    robot_world_to_sensor_tangent,
    sensor_pose,
    sensor_tangent_to_robot_world,
)
from .gtsam_marginals import GTSAM_ERRORS, Marginals, cholesky_gave_up
from .jcbb import estimator_jcbb, pair_innovations
from .landmarks import COUNTER, HITS, KEEP_ALL, OracleLandmarks, policy_of
from .map_matching import match_maps
from .map_objective import (
    Objective,
    association_counts,
    drop_price,
    loss_bound,
    measurement_volume,
    penalised_objective,
)
from .map_search import densest_cluster, removal_candidates, split_gain, split_in_two
from .models import (
    MotionModel,
    expected_measurement,
    gaussian_log_likelihood,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    mahalanobis_squared,
    measurement_residual,
    measurement_with_jacobians,
)
from .params import GtsamParams

REVISION_ITERATIONS = 20   # Levenberg-Marquardt iterations of a revision's re-optimisation
# At most this many re-observed landmarks of a step are eliminated with the newest pose, in the
# root (:meth:`GtsamSmoother._root_ordering`); past it none: under heavy clutter (``bench
# --clutter 200``, about 200 re-observed per step) a root that dense costs more than the joint
# marginals it saves (about 100 against 51-55 ms per step in the unconstrained order).
ROOT_LANDMARKS = 32
# The landmarks whose squared bound distance (the pre-gate's,
# :meth:`GtsamSmoother._pregate_distances`) to some observation of the step is at most this many
# pre-gate thresholds are the next step's likely candidates; they go into the root too, up to
# ROOT_SIZE landmarks in all (`_root_ordering`). Measured on ``large`` (ms per step over the
# last tenth): 2 and 4 thresholds alike, 8 slower (its larger root costs the update more than
# the marginals gain); 64 landmarks in all 27.6-28.9, 32 34.6-35.2 (more candidates left out of
# the root), 96 36 (the update again).
ROOT_NEAR = 4.0
ROOT_SIZE = 64
REASSOCIATION_BLOCK = 256   # steps the final re-association scores at once (bounds its memory)
# The map search (module docstring, "Map search"): a move is ranked after this many rounds of
# (re-associate, re-optimise), and the best one settled to a fixed point before it is kept.
MAP_TRIAL_ROUNDS = 2
MAP_MIN_OBSERVATIONS = 5    # observations a landmark started by a birth or a split needs
BIRTH_RADIUS = 2.0          # a birth's group: within this many sensor range sigmas of one point
REMOVAL_RADIUS = 4.0        # a landmark with another this near (range sigmas) may be removed
# Splits and removals a round scores at most, each kind ranked (map_search.py): a round's cost
# then does not grow with the map.
MAP_MOVES_PER_KIND = 16
# A loop-closure hypothesis is built on two young landmarks at least this many tolerances
# apart: closer pairs fix the rotation too poorly to test the others.
LOOP_SEPARATION = 3.0
LOOP_YOUNG_MAX = 30         # young landmarks a loop-closure search takes at most (its cost)
# Ranges at most this many sensor range sigmas are degenerate (:func:`degenerate_observations`).
DEGENERATE_RANGE = 1e-9
class MarginalError(RuntimeError):
    """GTSAM could not give a joint marginal the association needs (with either factorisation);
    a RuntimeError, so every handler of GTSAM's errors takes it too."""


def odometry_jacobian(motion: MotionModel, control: np.ndarray, offset: float) -> np.ndarray:
    """J (3, k): d xi / d u, the control's effect on the sensor-pose increment dS = M^-1 dX M in
    the tangent space of the measured increment (the frame of GTSAM's Between noise)."""
    d = motion.relative_motion(control)
    V = motion.jacobian_control(np.zeros(3), control)
    return mount(offset).inverse().AdjointMap() @ body_to_world(float(d[2])).T @ V


def odometry_factor_terms(motion: MotionModel, control: np.ndarray, offset: float,
                          floor: tuple[float, float]) -> tuple[gtsam.Pose2, np.ndarray]:
    """The sensor-pose increment dS (Pose2) of one control and its covariance (3, 3) in dS's
    tangent space: J M(u) J^T + diag(f_xy^2, f_xy^2, f_th^2)."""
    control = np.asarray(control, dtype=float)
    d = motion.relative_motion(control)
    M = mount(offset)
    dS = M.inverse().compose(gtsam.Pose2(*map(float, d))).compose(M)
    J = odometry_jacobian(motion, control, offset)
    cov = J @ motion.control_covariance(control) @ J.T
    cov = 0.5 * (cov + cov.T) + np.diag([floor[0] ** 2, floor[0] ** 2, floor[1] ** 2])
    return dS, cov


def observation_factor(pose_key: int, landmark_key: int, z: np.ndarray,
                       noise: gtsam.noiseModel.Base) -> gtsam.BearingRangeFactor2D:
    """BearingRangeFactor2D for z = (range, bearing) (the shared order) from a sensor pose."""
    return gtsam.BearingRangeFactor2D(pose_key, landmark_key, gtsam.Rot2(float(z[1])),
                                      float(z[0]), noise)


def observation_noise(sigma_range: float, sigma_bearing: float,
                      huber: float | None = None) -> gtsam.noiseModel.Base:
    """Noise of a bearing-range factor: sigmas ordered [bearing, range] like its error vector;
    wrapped in a Huber kernel (threshold ``huber`` in sigmas) when given."""
    return _robust(gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_bearing, sigma_range])),
                   huber)


def _robust(base: gtsam.noiseModel.Base, huber: float | None) -> gtsam.noiseModel.Base:
    """``base`` in a Huber kernel of threshold ``huber`` (sigmas), or ``base`` for None."""
    if huber is None:
        return base
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), base)


def _is_observation(factor: gtsam.NonlinearFactor) -> bool:
    """Whether a factor of the smoother's graph is an observation: the only factors on a
    landmark (the nominal BearingRangeFactor2D and the calibrated CustomFactor alike)."""
    keys = factor.keys()
    return any(gtsam.Symbol(key).chr() == ord("l") for key in keys)


@dataclass
class _CalibratedStep:
    """The calibrated prediction of a step's new pose (module docstring, "Self-calibration").

    controls (m, k): the logged controls since the last correction (m = 0: none);
    x (3,): the predicted robot-centre pose g(x_{k-1}, a(u, c)) with the current estimate of c;
    A (r, r), r = 3 + p: d(x_k, c) / d(X(k-1), C(0)), from X(k-1)'s tangent and c to the new
        robot-centre pose's world-frame perturbation and c;
    noise (r, r): the odometry noise of x_k in the world frame, zero in c's rows and columns;
    S_pred: the predicted sensor pose (the new variable's initial value).
    """

    controls: np.ndarray
    x: np.ndarray
    A: np.ndarray
    noise: np.ndarray
    S_pred: gtsam.Pose2

    def robot_cov(self, joint: np.ndarray) -> np.ndarray:
        """(r, r) covariance of (x_k world, c) from the joint marginal (r, r) of (X(k-1), C(0))
        (X's tangent frame)."""
        return _sym(self.A @ joint @ self.A.T + self.noise)


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


# --- the estimator ----------------------------------------------------------------------------
def degenerate_observations(z: np.ndarray, sigma_range: float) -> np.ndarray:
    """(n,) which of the observations ``z`` (n, 2) are at (next to) zero range, at most
    DEGENERATE_RANGE range sigmas: the range's Jacobian is undefined there, so such an
    observation constrains nothing to first order and a landmark started from it alone is
    indeterminate (Cholesky refuses the system, QR would accept it). The smoother drops them
    (the filters start a landmark at the sensor, which later observations from elsewhere
    determine)."""
    return np.asarray(z, dtype=float).reshape(-1, 2)[:, 0] <= DEGENERATE_RANGE * sigma_range


class GtsamSmoother(Estimator):
    """Factor-graph SLAM on GTSAM (see the module docstring for the graph and the frames).

    Parameters: :class:`estimators.params.GtsamParams`.
    """

    name = "gtsam"

    @classmethod
    def build(cls, params: GtsamParams, rng: np.random.Generator) -> Estimator:
        """One smoother, or with ``hypotheses`` the multi-hypothesis smoother around it
        (``estimators/gtsam_hypotheses.py``)."""
        if params.hypotheses:
            from .gtsam_hypotheses import MultiHypothesisSmoother
            return MultiHypothesisSmoother(params, rng)
        return cls(params, rng)

    def __init__(self, params: GtsamParams, rng: np.random.Generator) -> None:
        if params.hypotheses:
            raise ValueError("GtsamSmoother is one hypothesis: build it with "
                             "GtsamSmoother.build (make_estimator) to run hypotheses")
        super().__init__(params, rng)
        sensor = params.sensor
        self.offset = float(sensor.offset)
        self.Q = sensor.Q                      # (2, 2) in the shared (range, bearing) order
        self.floor = params.odometry_floor or (ODOMETRY_FLOOR * sensor.sigma_range,
                                               ODOMETRY_FLOOR * sensor.sigma_bearing)
        self.prefilter = params.prefilter
        self.final_covariances = params.final_covariances
        self.criterion = params.association
        self.gate = chi2_gate(params.gate_probability)
        self.outlier_gate = (math.inf if params.outlier_probability is None
                             else chi2_gate(params.outlier_probability))
        self.merge_gate = chi2_gate(params.merge_probability)
        self.reassociation_gate = (math.inf if params.reassociate_probability is None
                                   else chi2_gate(params.reassociate_probability))
        # Squared-distance bound of the pre-gate (module docstring).
        self.pregate = pregate_threshold(self.criterion, params.min_likelihood, self.Q,
                                         self.gate)
        self.obs_noise = observation_noise(sensor.sigma_range, sensor.sigma_bearing,
                                           params.robust_kernel)
        # Self-calibration (module docstring): the calibration variable C(0) and the calibrated
        # factors, whose error is ordered (range, bearing).
        self.calib = calibration_of(params)
        self.cal_obs_noise = _robust(gtsam.noiseModel.Diagonal.Sigmas(
            np.array([sensor.sigma_range, sensor.sigma_bearing])), params.robust_kernel)
        self._controls: list[np.ndarray] = []   # logged controls since the last correction

        # Relinearisation thresholds per variable type, in sensor sigmas so that they mean the
        # same in any length unit (pose: body x, y and heading; landmark: x, y).
        t = params.relinearize_threshold
        thresholds = gtsam.ISAM2ThresholdMap()
        sr, sb = sensor.sigma_range, sensor.sigma_bearing
        thresholds.insert(("x", np.array([t * sr, t * sr, t * sb])))
        thresholds.insert(("l", np.array([t * sr, t * sr])))
        if self.calib is not None:
            # in prior sigmas, which for the offsets are the sensor sigmas; iSAM2 needs a
            # threshold for every variable type it holds
            thresholds.insert(("c", t * self.calib.prior_sigma))
        isam_params = gtsam.ISAM2Params()
        isam_params.setRelinearizeThreshold(thresholds)
        isam_params.relinearizeSkip = params.relinearize_skip
        self.isam_params = isam_params
        self.isam = gtsam.ISAM2(isam_params)
        self.graph = gtsam.NonlinearFactorGraph()  # every accepted factor (for rebuilds, finish)

        # Landmarks by id (ids are 0, 1, 2, ... = index).
        self.policy = policy_of(params)
        self.tracks = self.policy.started(0)     # (M, 3) landmark policy state, by landmark id
        self.pruned = np.zeros(0, dtype=bool)     # (M,) no longer a candidate nor reported
        self.gone = np.zeros(0, dtype=bool)       # (M,) merged away or left without factors
        self.alias = np.zeros(0, dtype=int)       # (M,) the id each landmark was merged into
        self.oracle = OracleLandmarks()
        self.lm_mean = np.zeros((0, 2))        # (M, 2) after the last update
        self.lm_cov = np.zeros((0, 2, 2))      # (M, 2, 2) marginals after the last update

        self.k = 0                             # pose index of the latest pose X(k)
        self._pending: tuple[gtsam.Pose2, np.ndarray] | None = None
        self.assoc_history: list[np.ndarray] = []   # per step (n,) landmark ids, revised
        self.online_history: list[np.ndarray] = []  # per step (n,) the ids correct returned
        self.z_history: list[np.ndarray] = []       # per step (n, 2) observations
        self.failed_steps: set[int] = set()         # steps whose observations GTSAM refused
        self._batch_result: gtsam.Values | None = None   # finish's batch solution
        self.merged = 0                             # landmarks merged into others
        self.revisions = 0
        self.reassociation_rounds = 0               # final re-association rounds that changed
        self.loop_closures = 0                      # map matches applied (loop closure)
        self.map_search_info: dict[str, Any] = {}   # the map search's moves and objective
        self.oracle_run = False
        self.finishing = False   # in finish: no online step needs the cached estimate any more
        self.failures: list[str] = []
        self.failed: str | None = None
        self.online: list[np.ndarray] = []     # robot-centre online poses (dead-reckoning fallback)

        S0 = sensor_pose(params.start_pose, self.offset)
        J0 = robot_world_to_sensor_tangent(float(params.start_pose[2]), self.offset)
        # floored like the odometry, so that an exactly known start (zero covariance) works
        cov0 = _sym(J0 @ np.asarray(params.start_cov, dtype=float) @ J0.T) + self._floor_cov()
        # the calibration's latest estimate (p,) and the joint marginal of (newest pose, c)
        # (r, r), the pose in its tangent frame; None without a calibration
        self.c: np.ndarray | None = None
        self.xc_cov: np.ndarray | None = None
        try:
            graph = gtsam.NonlinearFactorGraph()
            graph.add(gtsam.PriorFactorPose2(X(0), S0,
                                             gtsam.noiseModel.Gaussian.Covariance(cov0)))
            values = gtsam.Values()
            values.insert(X(0), S0)
            if self.calib is not None:
                cal = self.calib
                self.c = cal.prior_mean.copy()
                self.xc_cov = np.zeros((3 + cal.dim, 3 + cal.dim))
                self.xc_cov[:3, :3] = cov0
                self.xc_cov[3:, 3:] = cal.prior_cov
                graph.add(gtsam.PriorFactorVector(
                    CALIBRATION_KEY, cal.prior_mean,
                    gtsam.noiseModel.Diagonal.Sigmas(cal.prior_sigma)))
                values.insert(CALIBRATION_KEY, cal.prior_mean)
            self.isam.update(graph, values)
            self.graph.push_back(graph)
        except GTSAM_ERRORS as e:     # e.g. a start covariance that is not positive definite
            self.failed = f"failed at the start pose prior: {_one_line(e)}"
            self.failures.append(self.failed)
        self.S = S0                            # latest sensor pose estimate
        self.S_cov = cov0                      # (3, 3) its marginal, tangent frame

    # --- interface -----------------------------------------------------------------------
    def predict(self, control: np.ndarray) -> None:
        dS, cov = odometry_factor_terms(self.params.motion, control, self.offset, self.floor)
        if self._pending is not None:           # two predicts without a correction: compose
            dS0, cov0 = self._pending
            A = dS.inverse().AdjointMap()
            dS, cov = dS0.compose(dS), _sym(A @ cov0 @ A.T + cov)
        self._pending = (dS, cov)
        if self.calib is not None:   # the calibrated factor takes the controls themselves
            self._controls.append(np.array(control, dtype=float).reshape(-1))

    def correct(self, z: np.ndarray) -> StepAssociations:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        n = len(z)
        out = StepAssociations.none(n)
        out.extras["candidates"] = np.zeros(n)
        dS, odo_cov = self._take_pending()
        step = self._calibrated_step()
        S_pred = self.S.compose(dS) if step is None else step.S_pred
        if self.failed is not None:
            return self._dead_reckon(z, S_pred, dS, odo_cov, out, step)

        active = np.flatnonzero(~self.pruned)
        pose = np.array([S_pred.x(), S_pred.y(), S_pred.theta()])
        visible = None   # which active landmarks the step expects in view (at its start)
        if len(active) and self.policy.needs_visibility:
            z_hat_all = (expected_measurement(pose, self.lm_mean[active], 0.0) if step is None
                         else self.calib.measure(step.x, self.lm_mean[active], self.c))
            visible = self.params.sensor.in_field_of_view(z_hat_all)
        # displaced, refused or degenerate: no update, no new landmark; the degenerate ones
        # take no part in the association either
        dropped = self._degenerate(z)
        use = np.flatnonzero(~dropped)
        za = z[use]
        lost = False   # the step's observations dropped by a GTSAM error
        near = np.zeros(0, dtype=int)   # the next step's likely candidates (_associate)
        try:
            if len(use) and len(active):
                near = self._associate(za, use, pose, dS, odo_cov, active, step, out, dropped)
        except MarginalError as e:   # GTSAM cannot give the candidates' marginal: no association
            self.failures.append(f"step {self.k}: the association's marginals: {e} "
                                 "(its observations dropped)")
            out.landmark_ids[:] = NO_LANDMARK
            out.nis[:] = np.nan
            dropped[:] = True
            lost = True
        matched = out.landmark_ids >= 0
        hits = out.landmark_ids[matched]
        # Every observation that matched none (and was not dropped) starts its own landmark.
        new = np.flatnonzero(~matched & ~dropped)
        out.landmark_ids[new] = len(self.tracks) + np.arange(len(new))
        out.is_new[new] = True
        self._commit(z, out, S_pred, dS, odo_cov, step, near)
        if not lost and self.k - 1 not in self.failed_steps:
            # the landmark policy hears of a step once its observations are in the graph: of a
            # dropped step (no association, or GTSAM refused its factors) neither hits nor misses
            if visible is not None:
                self.policy.expected(self.tracks, visible, where=active)
            self.policy.observed(self.tracks, hits)
        self.pruned[active] |= self.policy.removed(self.tracks[active])
        every = self.params.revise_every
        if (self.params.revise and every is not None and self.failed is None
                and len(self.assoc_history) % every == 0):
            self._revise()
        if (self.params.loop_closure and self.failed is None
                and len(self.assoc_history) % self.params.loop_closure_every == 0):
            self._close_loop()
        return out

    def _associate(self, za: np.ndarray, use: np.ndarray, pose: np.ndarray, dS: gtsam.Pose2,
                   odo_cov: np.ndarray, active: np.ndarray, step: _CalibratedStep | None,
                   out: StepAssociations, dropped: np.ndarray) -> np.ndarray:
        """The step's association of observations ``za`` (those at indices ``use``) against the
        ``active`` landmarks: pre-gate, exact innovations, the association rule, the outlier
        gate; writes ``out`` (landmark ids, NIS, candidates) and ``dropped`` in place. Returns
        the landmarks within ``ROOT_NEAR`` pre-gate thresholds of an observation, nearest
        first (none without the pre-gate): the next step's likely candidates, for
        :meth:`_root_ordering`. Raises :class:`MarginalError` where GTSAM cannot give the
        candidates' marginal."""
        cand = active
        near = np.zeros(0, dtype=int)
        if self.prefilter:
            d2 = self._pregate_distances(za, pose, dS, odo_cov, active, step)   # (n, A)
            passed = d2 <= self.pregate
            out.extras["candidates"][use] = passed.sum(axis=1)
            cand = active[np.any(passed, axis=0)]
            bound = d2.min(axis=0)                                              # (A,)
            wide = np.flatnonzero(bound <= ROOT_NEAR * self.pregate)
            near = active[wide[np.argsort(bound[wide], kind="stable")]]
        else:
            out.extras["candidates"][use] = len(active)
        if len(cand):
            joint = self.criterion == "jcbb"
            dz, S, Sigma = self._innovations(za, pose, dS, odo_cov, cand, joint=joint,
                                             step=step)
            d2 = mahalanobis_squared(dz, S)                  # (n, C)
            choice, displaced = self._choose(za, pose, cand, dz, S, d2, Sigma, step)
            dropped[use] |= displaced
            for a, i in enumerate(use):
                if choice[a] == NEW_LANDMARK:
                    continue
                if d2[a, choice[a]] > self.outlier_gate:     # refused as an outlier
                    dropped[i] = True
                    continue
                out.landmark_ids[i] = int(cand[choice[a]])
                out.nis[i] = float(d2[a, choice[a]])
        return near

    def _choose(self, z: np.ndarray, pose: np.ndarray, cand: np.ndarray, dz: np.ndarray,
                S: np.ndarray, d2: np.ndarray, Sigma: np.ndarray | None,
                step: _CalibratedStep | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The step's association rule: (n,) candidate index of each observation (NEW_LANDMARK:
        none) and (n,) whether it is displaced (an acceptable candidate went elsewhere: dropped).

        dz (n, C, 2), S (C, 2, 2), d2 (n, C) from :meth:`_innovations`; Sigma (3 + 2C, 3 + 2C)
        the world-frame joint covariance of (new sensor pose, candidates), needed by "jcbb"
        (with a calibration (r + 2C, r + 2C): of (new robot-centre pose, c, candidates))."""
        p = self.params
        ll = gaussian_log_likelihood(dz, S)
        if self.criterion == "jcbb":
            if step is None:
                nu, H = pair_innovations(pose, self.lm_mean[cand], z, 0.0)
            else:
                nu, H = self.calib.pair_innovations(step.x, self.lm_mean[cand], z, self.c)
            # the candidates' columns of Sigma follow the pose (and the calibration)
            result = estimator_jcbb(nu, H, Sigma, self.Q, p, ll, d2, self.gate,
                                    len(Sigma) - 2 * len(cand))
            return result.landmark, result.displaced
        if p.assignment == "sequential":
            return (choose_landmark(ll, d2, self.criterion, p.min_likelihood, self.gate),
                    np.zeros(len(z), dtype=bool))
        a = assign_exclusive(ll, d2, self.criterion, p.min_likelihood, self.gate)
        return a.landmark, a.displaced

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        self.oracle_run = True   # given associations are never revised
        self.policy = KEEP_ALL   # oracle runs confirm and prune nothing (estimators/landmarks.py)
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        truth_ids = np.asarray(truth_ids, dtype=int).reshape(-1)
        n = len(z)
        out = StepAssociations.none(n)
        dS, odo_cov = self._take_pending()
        step = self._calibrated_step()
        S_pred = self.S.compose(dS) if step is None else step.S_pred
        if self.failed is not None:
            return self._dead_reckon(z, S_pred, dS, odo_cov, out, step)
        next_id = len(self.tracks)
        degenerate = self._degenerate(z)
        for i in range(n):
            t = int(truth_ids[i])
            if t < 0 or degenerate[i]:
                continue
            lid = self.oracle.get(t)
            if lid is None:
                lid = next_id
                next_id += 1
                self.oracle.add(t, lid)
                out.is_new[i] = True
            out.landmark_ids[i] = lid
        # NIS against the landmarks that existed at the step's start (not a second observation
        # of a landmark started in this step)
        old = (out.landmark_ids >= 0) & (out.landmark_ids < len(self.tracks))
        if np.any(old):
            pose = np.array([S_pred.x(), S_pred.y(), S_pred.theta()])
            cand = np.unique(out.landmark_ids[old])
            dz, S, _ = self._innovations(z, pose, dS, odo_cov, cand, step=step)
            d2 = mahalanobis_squared(dz, S)
            for i in np.flatnonzero(old):
                nis = float(d2[i, np.searchsorted(cand, out.landmark_ids[i])])
                if nis > self.outlier_gate:    # a gross outlier: refused although given
                    out.landmark_ids[i] = NO_LANDMARK
                else:
                    out.nis[i] = nis
        self._commit(z, out, S_pred, dS, odo_cov, step)
        # A failed update drops the step's new landmarks: forget their truth ids too.
        self.oracle.keep_only(below=len(self.tracks))
        return out

    def usable_observations(self) -> np.ndarray:
        """(N,) over every observation so far, in order: not at (next to) zero range
        (:meth:`_degenerate`), the observations an association can use; those of steps GTSAM
        refused count too (they are dropped, whatever the association)."""
        if not self.z_history:
            return np.zeros(0, dtype=bool)
        return ~self._degenerate(np.concatenate(self.z_history))

    def _degenerate(self, z: np.ndarray) -> np.ndarray:
        """:func:`degenerate_observations` of ``z`` (n, 2) with this smoother's range sigma."""
        return degenerate_observations(z, self.params.sensor.sigma_range)

    def estimate(self) -> Estimate:
        theta = self.S.theta()
        J = sensor_tangent_to_robot_world(theta, self.offset)
        keep = self._reported_cached()
        return Estimate(robot_pose(self.S, self.offset), _sym(J @ self.S_cov @ J.T),
                        keep.copy(), self.lm_mean[keep].copy(), self.lm_cov[keep].copy())

    def finish(self) -> FinalEstimate:
        self.finishing = True
        if self.params.loop_closure and not self.oracle_run and self.failed is None:
            self._close_loop()
        if self.params.revise and not self.oracle_run and self.failed is None:
            self._revise()
        if self.params.reassociate and not self.oracle_run and self.failed is None:
            self._reassociate()
        if self.params.map_search and not self.oracle_run and self.failed is None:
            self._search_map()
        return self._final()

    def search_map(self) -> FinalEstimate | None:
        """After :meth:`finish` (with ``map_search = false``): the map search run on its fixed
        point, and the final estimate again; None when the search kept no move (``finish``'s
        estimate stands). The multi-hypothesis smoother searches from the hypothesis it keeps
        only."""
        if self.oracle_run or self.failed is not None:
            return None
        self._search_map()
        info = self.map_search_info
        if not info or not (info["births"] or info["splits"] or info["removals"]):
            return None
        return self._final()

    def map_search_entries(self) -> dict[str, Any]:
        """The map search's entries of ``info``: "map_search" (None when it did not run) and
        the moves it kept, "born_landmarks", "split_landmarks", "removed_landmarks"."""
        info = self.map_search_info
        return {"map_search": dict(info) if info else None,
                "born_landmarks": info.get("births"), "split_landmarks": info.get("splits"),
                "removed_landmarks": info.get("removals")}

    def _final(self) -> FinalEstimate:
        """The batch solve from the current graph and the final estimate (:meth:`finish`)."""
        assoc = (np.concatenate(self.assoc_history) if self.assoc_history
                 else np.zeros(0, dtype=int))
        keep = self._reported()
        info: dict[str, Any] = {
            "association": self.criterion, "landmarks_started": len(self.tracks),
            "landmarks_pruned": int(np.sum(self.pruned)), "failures": list(self.failures),
            "factors": int(self.graph.size()),
            "factorization": self.isam_params.getFactorization(),
            "revisions": self.revisions, "merged_landmarks": self.merged,
            "reassociation_rounds": self.reassociation_rounds,
            "loop_closures": self.loop_closures,
            "revised_associations": self._revised_count(assoc),
            **self.map_search_entries(),
        }
        if self.failed is None:
            try:
                initial = self.isam.calculateEstimate()
            except GTSAM_ERRORS as e:
                self.failed = f"failed at the end: {_one_line(e)}"
        if self.failed is not None:      # the online (partly dead-reckoned) estimate
            keep = self._reported_cached()
            if self.calib is not None:
                info["calibration"] = self.calib.report(self.c, self.xc_cov[3:, 3:])
            return FinalEstimate(np.array(self.online).reshape(-1, 3), None, keep,
                                 self.lm_mean[keep], self.lm_cov[keep], assoc,
                                 status=self.failed, info=info)
        status = "ok"
        t0 = time.perf_counter()
        try:
            lm_params = gtsam.LevenbergMarquardtParams()
            optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, initial, lm_params)
            result = optimizer.optimize()
            info["batch_iterations"] = int(optimizer.iterations())
            info["batch_error_before"] = float(self.graph.error(initial))
            info["batch_error_after"] = float(self.graph.error(result))
        except GTSAM_ERRORS as e:
            result = initial
            status = f"batch solve failed, iSAM2 estimate kept: {_one_line(e)}"
        info["batch_seconds"] = time.perf_counter() - t0

        traj = self._trajectory(result)
        lms = np.array([result.atPoint2(L(int(j))) for j in keep]).reshape(-1, 2)
        traj_cov: np.ndarray | None = None
        lm_cov = self.lm_cov[keep]
        marg: Marginals | None = None
        self._batch_result = result
        if self.final_covariances:
            traj_cov, lm_cov, marg, status = self._final_marginals(result, keep, status, info)
        if self.calib is not None:
            info["calibration"] = self._calibration_report(result, marg, info)
        return FinalEstimate(traj.reshape(-1, 3), traj_cov, keep, lms, lm_cov, assoc,
                             status=status, info=info)

    def objective(self) -> Objective | None:
        """J (``estimators/map_objective.py``) of the batch solution of :meth:`finish` with the
        final associations; None before a batch solution exists."""
        if self._batch_result is None:
            return None
        return self._objective_at(self.graph, self._batch_result, self.assoc_history)

    def _objective_at(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      assoc: list[np.ndarray]) -> Objective:
        """J of the per-step associations ``assoc`` whose graph is ``graph``, at ``values``."""
        flat = _flat(assoc)
        ids = np.unique(flat[flat >= 0])
        positions = np.array([values.atPoint2(L(int(j))) for j in ids]).reshape(-1, 2)
        return penalised_objective(graph.error(values), flat, self.usable_observations(),
                                   self._z_flat(), self._obs_step(), self.k,
                                   self._trajectory(values), ids, positions, self.params.sensor)

    def _trajectory(self, values: gtsam.Values) -> np.ndarray:
        """(T, 3) the robot-centre poses after steps 0..T-1 (X(1)..X(T)) in ``values``."""
        return np.array([robot_pose(values.atPose2(X(k)), self.offset)
                         for k in range(1, self.k + 1)]).reshape(-1, 3)

    def _z_flat(self) -> np.ndarray:
        """(N, 2) every observation so far, in order."""
        return np.concatenate(self.z_history) if self.z_history else np.zeros((0, 2))

    def _obs_step(self) -> np.ndarray:
        """(N,) the step of every observation so far."""
        return np.repeat(np.arange(len(self.z_history)), [len(z) for z in self.z_history])

    def batch_landmarks(self, ids: np.ndarray) -> np.ndarray | None:
        """Positions (n, 2) of landmarks ``ids`` (n,) in the batch solution of :meth:`finish`,
        reported or not (tentative and pruned landmarks keep their factors); None before a
        batch solution exists."""
        if self._batch_result is None:
            return None
        return np.array([self._batch_result.atPoint2(L(int(j))) for j in ids]).reshape(-1, 2)

    def add_final_covariances(self, final: FinalEstimate) -> FinalEstimate:
        """``final``, this smoother's :meth:`finish` with ``final_covariances = false``, with the
        smoothed marginals of its poses and landmarks (the multi-hypothesis smoother computes
        them for the hypothesis it keeps only); ``final`` itself when there is no batch
        solution."""
        result = self._batch_result
        if result is None or final.trajectory_cov is not None:
            return final
        info = dict(final.info)
        traj_cov, lm_cov, _, status = self._final_marginals(result, final.landmark_ids,
                                                            final.status, info)
        return FinalEstimate(final.trajectory, traj_cov, final.landmark_ids, final.landmarks,
                             lm_cov, final.associations, status=status, info=info)

    def _final_marginals(self, result: gtsam.Values, keep: np.ndarray, status: str,
                         info: dict[str, Any]
                         ) -> tuple[np.ndarray | None, np.ndarray, Marginals | None, str]:
        """(trajectory covariances (T, 3, 3), landmark covariances (M, 2, 2) of ``keep``, the
        marginals, status) at the batch solution; on a GTSAM failure no trajectory covariances,
        the cached landmark ones and the failure in the status (if it was "ok")."""
        t1 = time.perf_counter()
        T = self.k
        try:
            marg = Marginals(self.graph, result)
            traj_cov = np.empty((T, 3, 3))
            for k in range(1, T + 1):
                J = sensor_tangent_to_robot_world(result.atPose2(X(k)).theta(), self.offset)
                traj_cov[k - 1] = _sym(J @ marg.marginalCovariance(X(k)) @ J.T)
            lm_cov = np.array([marg.marginalCovariance(L(int(j))) for j in keep]
                              ).reshape(-1, 2, 2)
        except GTSAM_ERRORS as e:
            marg, traj_cov, lm_cov = None, None, self.lm_cov[keep]
            if status == "ok":
                status = f"final marginals failed: {_one_line(e)}"
        info["marginals_seconds"] = time.perf_counter() - t1
        if marg is not None:
            info["marginals_factorization"] = marg.factorization
        return traj_cov, lm_cov, marg, status

    def _calibration_report(self, values: gtsam.Values, marg: Marginals | None,
                            info: dict[str, Any]) -> dict[str, dict[str, float]]:
        """The calibration in ``values`` (the batch solution) with its marginal covariance, from
        ``marg`` when the final marginals were computed; iSAM2's last marginal when GTSAM fails
        (said in info["failures"]). The shape of EKF-SLAM's report (Calibration.report)."""
        c = np.asarray(values.atVector(CALIBRATION_KEY), dtype=float)
        try:
            if marg is None:
                marg = Marginals(self.graph, values)
            cov = _sym(marg.marginalCovariance(CALIBRATION_KEY))
        except GTSAM_ERRORS as e:
            info["failures"].append(f"calibration marginal failed, iSAM2's kept: "
                                    f"{_one_line(e)}")
            cov = self.xc_cov[3:, 3:]
        return self.calib.report(c, cov)

    # --- internals -------------------------------------------------------------------------
    def _floor_cov(self) -> np.ndarray:
        """diag(f_xy^2, f_xy^2, f_th^2) (3, 3), the odometry floor (module docstring)."""
        f = self.floor
        return np.diag([f[0] ** 2, f[0] ** 2, f[1] ** 2])

    def _take_pending(self) -> tuple[gtsam.Pose2, np.ndarray]:
        if self._pending is None:      # a correction without a prediction: no motion
            return gtsam.Pose2(), self._floor_cov()
        dS, cov = self._pending
        self._pending = None
        return dS, cov

    def _reported(self) -> np.ndarray:
        """Ids of the landmarks in the map: not pruned and not tentative."""
        return np.flatnonzero(~self.pruned & self.policy.reported(self.tracks))

    def _reported_cached(self) -> np.ndarray:
        """:meth:`_reported` with a cached mean: a step whose estimate could not be cached
        (the smoother then fails, :attr:`failed`) leaves its new landmarks without one."""
        keep = self._reported()
        return keep[keep < len(self.lm_mean)]

    def _predicted_pose_cov(self, dS: gtsam.Pose2, odo_cov: np.ndarray) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
        """A = Ad(dS^-1) (3, 3), which carries the last pose's tangent into the new pose's, and
        the new pose's marginal in its tangent frame: A P A^T + odo_cov (3, 3)."""
        A = dS.inverse().AdjointMap()
        return A, _sym(A @ self.S_cov @ A.T + odo_cov)

    def _calibrated_step(self) -> _CalibratedStep | None:
        """The calibrated prediction over the controls since the last correction, which it
        takes (module docstring, "Self-calibration"); None without a calibration."""
        if self.calib is None:
            return None
        cal, r = self.calib, 3 + self.calib.dim
        k = self.params.motion.control_dim
        controls = np.array(self._controls, dtype=float).reshape(-1, k)
        self._controls = []
        xa = robot_pose(self.S, self.offset)
        x, G, Cc = predict_chain(cal, xa, controls, self.c)
        F = np.eye(r)
        F[:3, :3], F[:3, 3:] = G, Cc
        T = np.eye(r)
        T[:3, :3] = sensor_tangent_to_robot_world(self.S.theta(), self.offset)
        # the factor's error is in the frame of x_{k-1}: its noise rotated into the world
        Wa = body_to_world(float(xa[2]))
        noise = np.zeros((r, r))
        noise[:3, :3] = Wa @ odometry_covariance(cal, controls, self.floor) @ Wa.T
        return _CalibratedStep(controls, x, F @ T, noise, sensor_pose(x, self.offset))

    def _set_predicted_cov(self, dS: gtsam.Pose2, odo_cov: np.ndarray,
                           step: _CalibratedStep | None) -> None:
        """The new pose's marginal (with a calibration also its joint with c) predicted from the
        cached ones, for a step that iSAM2 did not take or whose marginals failed."""
        if step is None:
            self.S_cov = self._predicted_pose_cov(dS, odo_cov)[1]
            return
        P = step.robot_cov(self.xc_cov)
        J = np.eye(len(P))
        J[:3, :3] = robot_world_to_sensor_tangent(float(step.x[2]), self.offset)
        self.xc_cov = _sym(J @ P @ J.T)
        self.S_cov = self.xc_cov[:3, :3].copy()

    def _pregate_distances(self, z: np.ndarray, pose: np.ndarray, dS: gtsam.Pose2,
                           odo_cov: np.ndarray, lms: np.ndarray,
                           step: _CalibratedStep | None = None) -> np.ndarray:
        """dz^T S_bound^-1 dz (n, A) with S_bound = 2 (Hx Px Hx^T + Hm Pm Hm^T) + Q from the
        marginals only (module docstring): a lower bound of the exact squared distance. With a
        calibration, Hx Px Hx^T is Hr Prr Hr^T of the robot block r = (pose, c) (the exact
        predicted joint of the newest pose and c, cached), and h is the calibrated model."""
        if step is not None:
            cal = self.calib
            m = self.lm_mean[lms]
            Hx, Hm, Hc = cal.measurement_jacobians(step.x, m, self.c)
            return pregate_distances(z, cal.measure(step.x, m, self.c),
                                     np.concatenate([Hx, Hc], axis=-1),    # (A, 2, r)
                                     step.robot_cov(self.xc_cov), Hm, self.lm_cov[lms], self.Q)
        _, P = self._predicted_pose_cov(dS, odo_cov)
        W = body_to_world(float(pose[2]))
        z_hat, Hx, Hm = measurement_with_jacobians(pose, self.lm_mean[lms], 0.0)  # (A, ...)
        return pregate_distances(z, z_hat, Hx, W @ P @ W.T, Hm, self.lm_cov[lms], self.Q)

    def _innovations(self, z: np.ndarray, pose: np.ndarray, dS: gtsam.Pose2,
                     odo_cov: np.ndarray, cand: np.ndarray, joint: bool = False,
                     step: _CalibratedStep | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """dz (n, C, 2) and S (C, 2, 2) of the observations against landmarks ``cand`` (C,),
        with the exact joint covariance of (new pose, landmark) (module docstring); with
        ``joint`` also Sigma (3 + 2C, 3 + 2C), the world-frame joint covariance of (new sensor
        pose (x, y, theta), m_cand[0], ..., m_cand[C-1]) (JCBB's P), else None.

        With a calibration (``step``), the calibrated model h_c (module docstring): from
        iSAM2's joint marginal of (X(k), C(0), candidates), propagated through the calibrated
        motion, the covariance of (new robot-centre pose, c, candidates) (world frame), with
        Hr = [dh_c/dx, dh_c/dc] (2, r), r = 3 + p, in place of Hx::

            S = Hr Prr Hr^T + Hr Prl Hm^T + (Hr Prl Hm^T)^T + Hm Pll Hm^T + Q

        and Sigma (r + 2C, r + 2C) JCBB's P on the state (pose, c, candidates) of
        :meth:`estimators.calibration.Calibration.pair_innovations`."""
        C = len(cand)
        lms = [L(int(j)) for j in cand]
        if step is None:
            r = 3
            J = self._joint_marginal([X(self.k), *lms])                    # (3 + 2C, 3 + 2C)
            A, P_new = self._predicted_pose_cov(dS, odo_cov)
            W = body_to_world(float(pose[2]))
            P_rr, T = W @ P_new @ W.T, W @ A                                # world frame
            z_hat, Hr, Hm = measurement_with_jacobians(pose, self.lm_mean[cand], 0.0)
        else:
            cal = self.calib
            r = 3 + cal.dim
            J = self._joint_marginal([X(self.k), CALIBRATION_KEY, *lms])   # (r + 2C, r + 2C)
            P_rr, T = step.robot_cov(J[:r, :r]), step.A
            m = self.lm_mean[cand]
            Hx, Hm, Hc = cal.measurement_jacobians(step.x, m, self.c)
            Hr = np.concatenate([Hx, Hc], axis=-1)                         # (C, 2, r)
            z_hat = cal.measure(step.x, m, self.c)
        P_rl = T @ J[:r, r:]                                               # (r, 2C)
        Prl = P_rl.reshape(r, C, 2).transpose(1, 0, 2)                     # (C, r, 2)
        idx = r + 2 * np.arange(C)
        Pll = np.stack([J[i:i + 2, i:i + 2] for i in idx]) if C else np.zeros((0, 2, 2))
        self.lm_cov[cand] = _sym(Pll)     # the cache's refresh (module docstring)
        HmT = np.swapaxes(Hm, 1, 2)
        cross = Hr @ Prl @ HmT
        S = (Hr @ P_rr @ np.swapaxes(Hr, 1, 2) + cross + np.swapaxes(cross, 1, 2)
             + Hm @ Pll @ HmT + self.Q)
        dz = measurement_residual(z[:, None, :], z_hat[None])
        Sigma = None
        if joint:
            Sigma = np.empty((r + 2 * C, r + 2 * C))
            Sigma[:r, :r] = P_rr
            Sigma[:r, r:] = P_rl
            Sigma[r:, :r] = P_rl.T
            Sigma[r:, r:] = J[r:, r:]
            Sigma = _sym(Sigma)
        return dz, _sym(S), Sigma

    def _commit(self, z: np.ndarray, out: StepAssociations, S_pred: gtsam.Pose2,
                dS: gtsam.Pose2, odo_cov: np.ndarray,
                step: _CalibratedStep | None = None,
                near: Sequence[int] | np.ndarray = ()) -> None:
        """Add the odometry factor, the observation factors and new landmarks; one iSAM2 update;
        refresh the cached estimate and marginals. Recovers from GTSAM errors (docstring).

        out.landmark_ids: the landmark of each observation (-1: none); ids from
        ``len(self.tracks)`` on are new and start at h^-1 of their first observation (the
        calibrated h_c^-1 with the current c when ``step`` is given). near: landmarks (ids)
        the next step will likely score, nearest first (:meth:`_root_ordering`)."""
        k = self.k + 1
        if step is None:
            odo = gtsam.BetweenFactorPose2(X(k - 1), X(k), dS,
                                           gtsam.noiseModel.Gaussian.Covariance(odo_cov))
        else:
            odo = calibrated_odometry_factor(X(k - 1), X(k), CALIBRATION_KEY, self.calib,
                                             step.controls, self.floor, offset=self.offset)
        pose = np.array([S_pred.x(), S_pred.y(), S_pred.theta()])
        obs_graph = gtsam.NonlinearFactorGraph()
        new_lms = gtsam.Values()
        new_ids: list[int] = []
        seen: list[int] = []           # the landmarks re-observed (keys)
        first = len(self.tracks)
        for i in np.flatnonzero(out.landmark_ids >= 0):
            lid = int(out.landmark_ids[i])
            if lid < first:
                seen.append(L(lid))
            elif not new_lms.exists(L(lid)):
                new_lms.insert(L(lid), inverse_measurement(pose, z[i], 0.0) if step is None
                               else self.calib.inverse(step.x, z[i], self.c)[0])
                new_ids.append(lid)
            obs_graph.add(self._observation_factor(X(k), L(lid), z[i]))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(odo)
        graph.push_back(obs_graph)
        values = gtsam.Values()
        values.insert(X(k), S_pred)
        values.insert(new_lms)
        try:
            rebuilt = self._update(graph, values, k, seen, [L(int(j)) for j in near])
        except GTSAM_ERRORS as e:
            self.failures.append(f"step {k - 1}: {_one_line(e)} (its observations dropped)")
            out.landmark_ids[:] = NO_LANDMARK
            out.is_new[:] = False
            out.nis[:] = np.nan
            new_ids = []
            self.failed_steps.add(k - 1)
            graph = gtsam.NonlinearFactorGraph()
            graph.add(odo)
            values = gtsam.Values()
            values.insert(X(k), S_pred)
            if not self._rebuild(graph, values, k):
                self.failed = f"failed at step {k - 1}: {_one_line(e)}"
                self.k = k
                self._dead_reckon_state(S_pred, dS, odo_cov, step)
                self._record(z, out)
                return
        else:
            if not rebuilt:   # a rebuild holds the step's factors already
                self.graph.push_back(graph)
        self._grow(len(new_ids))
        self.k = k
        self._record(z, out)
        self._refresh(S_pred, dS, odo_cov, step)

    def _grow(self, n: int) -> None:
        """The policy state and flags of ``n`` new landmarks, ids len(tracks) onwards: started,
        neither pruned nor gone, each its own alias."""
        first = len(self.tracks)
        self.tracks = np.concatenate([self.tracks, self.policy.started(n)])
        self.pruned = np.append(self.pruned, np.zeros(n, dtype=bool))
        self.gone = np.append(self.gone, np.zeros(n, dtype=bool))
        self.alias = np.append(self.alias, np.arange(first, first + n))

    def _observation_factor(self, key_x: int, key_l: int, z: np.ndarray
                            ) -> gtsam.NonlinearFactor:
        """The factor of observation z (2,) from sensor pose key_x of landmark key_l: GTSAM's
        bearing-range factor, or with a calibration the calibrated factor on C(0) too."""
        if self.calib is None:
            return observation_factor(key_x, key_l, z, self.obs_noise)
        return calibrated_observation_factor(key_x, key_l, CALIBRATION_KEY, self.calib, z,
                                             self.cal_obs_noise, offset=self.offset)

    def _record(self, z: np.ndarray, out: StepAssociations) -> None:
        """Keep a step's observations and associations (for the final sequence and revision)."""
        self.assoc_history.append(out.landmark_ids.copy())
        self.online_history.append(out.landmark_ids.copy())
        self.z_history.append(np.array(z, dtype=float).reshape(-1, 2))

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int,
                seen: Sequence[int] = (), near: Sequence[int] = ()) -> bool:
        """One iSAM2 update under :meth:`_root_ordering`'s ordering constraint (``seen``: the
        keys of the landmarks the step re-observed; ``near``: keys of landmarks the next step
        will likely score, nearest first, re-eliminated into the root while room is left).
        Returns whether the step went into a rebuilt iSAM2 (whose graph then holds it).

        Cholesky can meet a pivot it cannot take on an ill-conditioned log (a long chain of
        tight headings under loose positions: Victoria Park), in any elimination order. Then
        the run goes on with QR, which is stable there and slower: a fresh iSAM2 over every
        accepted factor plus this step's, and QR for every later update
        (``info["factorization"]``). Raises GTSAM's error when QR fails too, and any other
        error as it is."""
        # an unknown key in extraReelimKeys ends the process in GTSAM instead of raising
        near = [key for key in near if self.isam.valueExists(key)]
        groups, extra = self._root_ordering(k, seen, near)
        try:
            self.isam.update(graph, values, [], groups, None, extra)
        except GTSAM_ERRORS as e:
            if not cholesky_gave_up(e) or not self._to_qr(graph, values, k):
                raise
            return True
        return False

    def _to_qr(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int) -> bool:
        """Go on with QR (:meth:`_update`): a fresh iSAM2 over every accepted factor plus
        ``graph`` (newest pose X(k)); False if the run is on QR already or the rebuild fails."""
        if self.isam_params.getFactorization() == "QR":
            return False
        self.isam_params.setFactorization("QR")
        return self._rebuild(graph, values, k)

    def _on_qr_if_needed(self, query: Callable[[], Any]) -> Any:
        """``query()`` of the iSAM2 (a marginal); where Cholesky gives up on it (the same
        ill-conditioning as in :meth:`_update`), asked again of the QR iSAM2."""
        try:
            return query()
        except GTSAM_ERRORS as e:
            if not cholesky_gave_up(e) or not self._to_qr(gtsam.NonlinearFactorGraph(),
                                                           gtsam.Values(), self.k):
                raise
            return query()

    def _joint_marginal(self, keys: list[int]) -> np.ndarray:
        """iSAM2's joint marginal covariance of ``keys`` (:meth:`_on_qr_if_needed`); raises
        :class:`MarginalError` where GTSAM cannot give it, also on QR."""
        try:
            return self._on_qr_if_needed(
                lambda: self.isam.jointMarginalCovariance(keys).fullMatrix())
        except GTSAM_ERRORS as e:
            raise MarginalError(_one_line(e)) from e

    def _root_ordering(self, k: int, seen: Sequence[int] = (), near: Sequence[int] = ()
                       ) -> tuple[gtsam.KeyGroupMap, gtsam.KeyList]:
        """iSAM2's ordering constraint that eliminates pose X(k) (and the calibration) last and
        the landmarks ``seen`` (keys: those the step re-observed, which the update
        re-eliminates) just before it, when there are at most ``ROOT_LANDMARKS`` of them; then,
        up to ``ROOT_SIZE`` in all, the first of the landmarks ``near`` (keys, nearest
        first), which the update must re-eliminate too: the returned extra keys, for
        ``ISAM2.update``'s ``extraReelimKeys``.

        The newest pose's marginal, asked for after every update, then sits at the end of the
        Bayes tree's root and costs one small block instead of a partial inverse of the root
        clique; the elimination order changes the cost, not the solution beyond round-off.
        Under heavy clutter, with hundreds of landmarks in the root clique, this is most of a
        step's time (module docstring, "Association"). The landmarks the step re-observed
        are most of the next step's candidates: in the root with the pose, their joint
        marginal with it comes from the root's conditional. Left to the unconstrained order,
        they sit in cliques just below the root whose shortcuts every update invalidates: on
        ``large``, at the end, the joint marginal of the newest pose and the 15 landmarks seen
        in the last 5 steps took 20 ms that way and 1.2 ms in the root. A landmark the step
        started has one factor, to the newest pose: it is a leaf below the root already, and
        constraining it would only widen the root.

        The next step's candidates that the step did not re-observe (on ``large``, the
        landmarks of the previous row coming into view) would still sit deep in the tree, and
        a joint marginal that holds one of them pays its path to the root: at the end of
        ``large`` 13 ms per step with one or more such candidates, 1.1 ms with none. The
        landmarks near the step's observations (``near``: squared bound distance within
        ``ROOT_NEAR`` pre-gate thresholds) are most of them; re-eliminated into the root, they
        bring the joint marginals over the last tenth of ``large`` from 20-26 to 5-7 ms per
        step, for 1-3 ms more in the update and in the cached estimate each.

        Every key of ``near`` must be a variable of the iSAM2: GTSAM ends the process (no
        exception) on an unknown key in ``extraReelimKeys``. :meth:`_update` keeps only those
        that exist."""
        root = list(dict.fromkeys(seen))   # a landmark the oracle gave twice counts once
        extra = gtsam.KeyList()
        if len(root) > ROOT_LANDMARKS:
            root = []
        else:
            have = set(root)
            for key in near:
                if len(have) >= ROOT_SIZE:
                    break
                if key not in have:
                    have.add(key)
                    root.append(key)
                    extra.push_back(key)
        groups = gtsam.KeyGroupMap()
        for key in root:
            groups.insert2(key, 1)
        # ccolamd needs group numbers below the count of re-eliminated variables: with no
        # landmark in the root (a step that re-observes none and has none near) the update
        # re-eliminates X(k-1) and X(k) alone
        last = 2 if root else 1
        groups.insert2(X(k), last)
        if self.calib is not None:
            groups.insert2(CALIBRATION_KEY, last)
        return groups, extra

    def _rebuild(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                 k: int) -> bool:
        """A fresh iSAM2 over every accepted factor plus ``graph`` (newest pose X(k)); False
        when that fails too."""
        try:
            isam = gtsam.ISAM2(self.isam_params)
            full = gtsam.NonlinearFactorGraph()
            full.push_back(self.graph)
            full.push_back(graph)
            init = self._accepted_values()
            init.insert(values)
            isam.update(full, init, [], self._root_ordering(k)[0])
        except GTSAM_ERRORS as e:
            self.failures.append(f"rebuild failed: {_one_line(e)}")
            return False
        self.isam = isam
        self.graph = full
        return True

    def _accepted_values(self) -> gtsam.Values:
        """The current estimate of the variables of accepted factors: poses X(0..k), landmarks
        L(0..M-1). A failed iSAM2 update may already hold the step's new variables."""
        try:
            current = self.isam.calculateEstimate()
        except GTSAM_ERRORS:
            current = self.isam.getLinearizationPoint()
        out = gtsam.Values()
        for i in range(self.k + 1):
            out.insert(X(i), current.atPose2(X(i)))
        for j in np.flatnonzero(~self.gone):
            out.insert(L(int(j)), current.atPoint2(L(int(j))))
        if self.calib is not None:
            out.insert(CALIBRATION_KEY, current.atVector(CALIBRATION_KEY))
        return out

    def _refresh(self, S_pred: gtsam.Pose2, dS: gtsam.Pose2, odo_cov: np.ndarray,
                 step: _CalibratedStep | None = None) -> None:
        """Cache the iSAM2 estimate and the marginals of the newest pose and active landmarks."""
        try:
            self._on_qr_if_needed(self._cache)
        except GTSAM_ERRORS as e:
            self.failed = f"failed at step {self.k - 1}: {_one_line(e)}"
            self.failures.append(self.failed)
            self._set_predicted_cov(dS, odo_cov, step)
            self.S = S_pred
        self.online.append(robot_pose(self.S, self.offset))

    def _cache(self, full: bool = False) -> None:
        """The iSAM2 estimate and marginals of the newest pose and of the landmarks still in the
        graph; raises GTSAM's errors. Landmark covariances: a new landmark's from its first
        observation, the others kept (module docstring); with ``full`` all from iSAM2."""
        # Only the newest pose and the landmarks: calculateEstimate() would cost O(T).
        S = self.isam.calculateEstimatePose2(X(self.k))
        c, xc_cov = self.c, self.xc_cov
        if self.calib is None:
            S_cov = _sym(self.isam.marginalCovariance(X(self.k)))
        else:
            # the joint of the newest pose and c: the next prediction and pre-gate need it
            c = np.asarray(self.isam.calculateEstimateVector(CALIBRATION_KEY), dtype=float)
            xc_cov = _sym(self.isam.jointMarginalCovariance([X(self.k), CALIBRATION_KEY]
                                                            ).fullMatrix())
            S_cov = xc_cov[:3, :3].copy()
        M = len(self.tracks)
        old = min(M, len(self.lm_mean))
        mean = np.zeros((M, 2))
        mean[:old] = self.lm_mean[:old]           # gone landmarks keep theirs
        cov = np.zeros((M, 2, 2))
        for j in np.flatnonzero(~self.gone):
            mean[j] = self.isam.calculateEstimatePoint2(L(int(j)))
        refresh = ~self.gone & ~self.pruned
        if full:
            for j in np.flatnonzero(refresh):
                cov[j] = _sym(self.isam.marginalCovariance(L(int(j))))
        else:
            cov[:old] = self.lm_cov[:old]
            fresh = np.flatnonzero(refresh & (cov[:, 0, 0] <= 0.0))
            if len(fresh):
                cov[fresh] = self._first_marginals(fresh, S, S_cov, c, xc_cov)
        self.S, self.S_cov, self.lm_mean, self.lm_cov = S, S_cov, mean, cov
        self.c, self.xc_cov = c, xc_cov

    def _cache_rebuilt(self) -> None:
        """:meth:`_cache` with every landmark's marginal from iSAM2, after the graph was rebuilt
        (revision, re-association, map search); on QR where Cholesky gives up on it."""
        self._on_qr_if_needed(lambda: self._cache(full=True))

    def _first_marginals(self, lms: np.ndarray, S: gtsam.Pose2, S_cov: np.ndarray,
                         c: np.ndarray | None = None, xc_cov: np.ndarray | None = None
                         ) -> np.ndarray:
        """(K, 2, 2) the marginals of landmarks ``lms`` started at the newest step, from their
        one observation z: Jx Px Jx^T + Jz Q Jz^T at the new sensor pose (module docstring).
        With a calibration, of the calibrated h_c^-1 at the robot-centre pose and c:
        Jr Prr Jr^T + Jz Q Jz^T with Jr = [Jx, Jc] and Prr the joint of the pose and c (r, r)
        (``xc_cov``, the pose in its tangent frame), since c's uncertainty enters too."""
        z = self.z_history[-1]
        ids = self.assoc_history[-1]
        pose = np.array([S.x(), S.y(), S.theta()])
        if self.calib is None:
            W = body_to_world(float(pose[2]))
            Px = W @ S_cov @ W.T
        else:
            x = robot_pose(S, self.offset)
            W = np.eye(len(xc_cov))
            W[:3, :3] = sensor_tangent_to_robot_world(S.theta(), self.offset)
            Px = W @ xc_cov @ W.T                               # (r, r) (pose, c)
        out = np.empty((len(lms), 2, 2))
        for a, j in enumerate(lms.tolist()):
            hit = np.flatnonzero(ids == j)
            if not len(hit):       # not started by the newest step: ask iSAM2
                out[a] = _sym(self.isam.marginalCovariance(L(int(j))))
                continue
            zi = z[hit[0]]
            if self.calib is None:
                Jx = inverse_jacobian_pose(pose, zi, 0.0)
                Jz = inverse_jacobian_measurement(pose, zi, 0.0)
            else:
                _, Jpose, Jz, Jc = self.calib.inverse(x, zi, c)
                Jx = np.concatenate([Jpose, Jc], axis=-1)       # (2, r)
            out[a] = _sym(Jx @ Px @ Jx.T + Jz @ self.Q @ Jz.T)
        return out

    def _dead_reckon_state(self, S_pred: gtsam.Pose2, dS: gtsam.Pose2,
                           odo_cov: np.ndarray, step: _CalibratedStep | None = None) -> None:
        self._set_predicted_cov(dS, odo_cov, step)
        self.S = S_pred
        self.online.append(robot_pose(self.S, self.offset))

    def _dead_reckon(self, z: np.ndarray, S_pred: gtsam.Pose2, dS: gtsam.Pose2,
                     odo_cov: np.ndarray, out: StepAssociations,
                     step: _CalibratedStep | None = None) -> StepAssociations:
        """After a failure that could not be recovered: integrate the odometry only (with a
        calibration, the calibrated motion with the last estimate of c)."""
        self.k += 1
        self._dead_reckon_state(S_pred, dS, odo_cov, step)
        self._record(z, out)
        return out

    # --- revision (module docstring, "Revision") ---------------------------------------------
    def _revise(self) -> None:
        """Rounds of (decide merges and moves, rebuild, re-optimise) until a round changes
        nothing or ``max_revision_rounds``; the cached estimate then follows the new graph."""
        self.revisions += 1
        for _ in range(self.params.max_revision_rounds):
            if not self._revision_round():
                break
        if self.online:
            self.online[-1] = robot_pose(self.S, self.offset)

    def _revision_round(self) -> bool:
        """One round; True when it changed (and re-optimised) something."""
        M = len(self.tracks)
        live = np.flatnonzero(~self.gone & ~self.pruned)
        mean = np.full((M, 2), np.nan)
        cov = np.full((M, 2, 2), np.nan)
        try:
            values = self.isam.calculateEstimate()
            marg = Marginals(self.graph, values)
            for j in live:
                mean[j] = values.atPoint2(L(int(j)))
                cov[j] = _sym(marg.marginalCovariance(L(int(j))))
        except GTSAM_ERRORS as e:
            self.failures.append(f"revision after step {len(self.assoc_history) - 1} skipped: "
                                 f"{_one_line(e)}")
            return False
        assoc = [ids.copy() for ids in self.assoc_history]
        merges = self._merges(marg, mean, cov, live, assoc)
        mapping = np.arange(M)
        for a, b in merges:
            mapping[b] = a
        for ids in assoc:
            ids[ids >= 0] = mapping[ids[ids >= 0]]
        touched = np.array(sorted({j for pair in merges for j in pair}), dtype=int)
        moved = self._moves(values, marg, mean, cov, assoc, touched)
        if not merges and not moved:
            return False
        used = self._rebuild_from(assoc, values)
        if used is None:
            return False
        for a, b in merges:
            self.pruned[a] &= self.pruned[b]
            self.alias[self.alias == b] = a
        self.merged += len(merges)
        self._adopt(assoc, used, "a revision")
        return True

    def _adopt(self, assoc: list[np.ndarray], used: set[int], what: str,
               refresh: bool = True) -> None:
        """Bookkeeping after the graph was rebuilt from ``assoc`` (:meth:`_rebuild_from`), whose
        landmarks are ``used``: the policy state follows the associations each landmark now
        has (one that had none, started by the map search, counts its first observation as its
        start, not as a hit, as a landmark started online does), a landmark left without
        observations leaves (gone and pruned), and with ``refresh`` the cached estimate follows
        the new graph (``what`` names the change in a failure: during the run the smoother
        then fails, since its next step needs that estimate; in :meth:`finish` the failure is
        recorded and the batch solve goes on from the new graph, which is sound)."""
        M = len(self.tracks)
        now, was = _counts(assoc, M), _counts(self.assoc_history, M)
        delta = now - was
        delta[(was == 0) & (now > 0)] -= 1   # a new landmark: its first observation starts it
        self.tracks[:, HITS] += delta
        self.tracks[:, COUNTER] += self.policy.HIT * delta
        empty = np.ones(M, dtype=bool)
        empty[list(used)] = False
        self.gone |= empty
        self.pruned |= empty
        self.assoc_history = assoc
        if not refresh:
            return
        try:
            self._cache_rebuilt()
        except GTSAM_ERRORS as e:
            if self.finishing:
                self.failures.append(f"cache after {what} at the end: {_one_line(e)}")
                return
            self.failed = f"failed after {what} at step {self.k - 1}: {_one_line(e)}"
            self.failures.append(self.failed)

    def _close_loop(self) -> bool:
        """Loop closure by map matching (module docstring); True when a match was applied."""
        p = self.params
        k = len(self.assoc_history)
        M = len(self.tracks)
        # Each landmark's first observation as the associations now stand (a revision may have
        # moved older observations to a landmark started later).
        steps = _seen_at(self.assoc_history)
        first = np.full(M, k, dtype=int)
        for j, at in steps.items():
            first[j] = min(at)
        live = np.flatnonzero(~self.gone & ~self.pruned & (first < k))
        is_young = first[live] >= k - p.loop_closure_window
        young, old = live[is_young][-LOOP_YOUNG_MAX:], live[~is_young]
        need = p.loop_closure_matches
        if len(young) < need or len(old) < need:
            return False
        tol = p.loop_closure_tolerance * p.sensor.sigma_range
        shift = float(p.loop_closure_shift)
        Y, O = self.lm_mean[young], self.lm_mean[old]
        # an old landmark no young one can reach cannot pair
        reach = np.linalg.norm(O[:, None] - Y[None], axis=2).min(axis=1) <= shift + tol
        old, O = old[reach], O[reach]
        if len(old) < need:
            return False
        # Two landmarks seen in one step are two (mutual exclusion), as for a revision's merge.
        allowed = np.array([[steps[int(y)].isdisjoint(steps[int(o)]) for o in old]
                            for y in young], dtype=bool).reshape(len(young), len(old))
        match = match_maps(Y, O, tol, LOOP_SEPARATION * tol, shift, allowed)
        if (match is None or len(match.pairs) < need
                or match.false_alarms > p.loop_closure_false_alarms):
            return False
        merged = young[match.pairs[:, 0]]
        survivor = old[match.pairs[:, 1]]
        mapping = np.arange(M)
        mapping[merged] = survivor
        assoc = [ids.copy() for ids in self.assoc_history]
        for ids in assoc:
            ids[ids >= 0] = mapping[ids[ids >= 0]]
        try:
            values = self.isam.calculateEstimate()
        except GTSAM_ERRORS as e:
            self.failures.append(f"loop closure after step {k - 1} skipped: {_one_line(e)}")
            return False
        # Start the re-optimisation from the match: the poses since the robot came back (the
        # first merged landmark's first observation) and the young landmarks seen since then
        # moved by T, so that Levenberg-Marquardt starts near the closed loop rather than
        # metres from it.
        init = gtsam.Values(values)
        back = int(first[merged].min())      # the step the robot came back at
        moved = [values.atPose2(X(i)) for i in range(back + 1, self.k + 1)]
        xy = match.apply(np.array([[S.x(), S.y()] for S in moved]).reshape(-1, 2))
        for i, S, (x, y) in zip(range(back + 1, self.k + 1), moved, xy.tolist(), strict=True):
            init.update(X(i), gtsam.Pose2(x, y, S.theta() + match.rotation))
        for j in young[~np.isin(young, merged) & (first[young] >= back)]:
            if values.exists(L(int(j))):
                init.update(L(int(j)), match.apply(values.atPoint2(L(int(j)))))
        used = self._rebuild_from(assoc, init, "loop closure")
        if used is None:
            return False
        for a, b in zip(survivor.tolist(), merged.tolist(), strict=True):
            self.alias[self.alias == b] = a
        self.merged += len(merged)
        self.loop_closures += 1
        self._adopt(assoc, used, "a loop closure")
        if self.online:
            self.online[-1] = robot_pose(self.S, self.offset)
        return True

    def _reassociate(self) -> None:
        """The final re-association (module docstring): rounds to a fixed point, at most
        ``max_reassociation_rounds``, then the cached estimate from the last graph."""
        for _ in range(self.params.max_reassociation_rounds):
            if not self._reassociation_round():
                break
            self.reassociation_rounds += 1
        if not self.reassociation_rounds:
            return
        try:
            self._cache_rebuilt()
        except GTSAM_ERRORS as e:   # the graph is sound: the batch solve goes on from it
            self.failures.append(f"cache after the final re-association: {_one_line(e)}")
            return
        if self.online:
            self.online[-1] = robot_pose(self.S, self.offset)

    def _reassociation_round(self) -> bool:
        """One round of the final re-association; True when it changed (and re-optimised)
        something."""
        try:
            values = self.isam.calculateEstimate()
        except GTSAM_ERRORS as e:
            self.failures.append(f"final re-association skipped: {_one_line(e)}")
            return False
        targets = self._reported()
        if not len(targets):
            return False
        assoc, changed = self._reassociation_pass(values, targets, self.assoc_history)
        if not changed:
            return False
        used = self._rebuild_from(assoc, values, "final re-association round")
        if used is None:
            return False
        self._adopt(assoc, used, "the final re-association", refresh=False)
        return True

    def _reassociation_pass(self, values: gtsam.Values, targets: np.ndarray,
                            assoc_in: list[np.ndarray]) -> tuple[list[np.ndarray], int]:
        """Every observation of ``assoc_in`` (per step) associated again with the landmarks
        ``targets`` at ``values`` (final re-association (a), (b)); returns the new per-step
        associations and how many changed. The steps are scored REASSOCIATION_BLOCK at a time,
        each block's observations padded to its largest step with NaN (never accepted: also the
        zero-range ones), and assigned together
        (:func:`estimators.association.assign_exclusive` decides each step apart)."""
        m = np.array([values.atPoint2(L(int(j))) for j in targets]).reshape(-1, 2)
        c = None if self.calib is None else values.atVector(CALIBRATION_KEY)
        gate = min(self.reassociation_gate, self._drop_bound(assoc_in))
        assoc = [ids.copy() for ids in assoc_in]
        steps = [s for s, ids in enumerate(assoc) if len(ids) and s not in self.failed_steps]
        changed = 0
        for a in range(0, len(steps), REASSOCIATION_BLOCK):
            block = steps[a:a + REASSOCIATION_BLOCK]
            z = np.full((len(block), max(len(assoc[s]) for s in block), 2), np.nan)
            for b, s in enumerate(block):
                zs = self.z_history[s]
                z[b, :len(zs)] = np.where(self._degenerate(zs)[:, None], np.nan, zs)
            sensor = [values.atPose2(X(s + 1)) for s in block]
            if c is None:
                pose = np.array([[Sk.x(), Sk.y(), Sk.theta()] for Sk in sensor])
                z_hat = expected_measurement(pose[:, None, :], m[None], 0.0)   # (B, T, 2)
            else:
                pose = np.array([robot_pose(Sk, self.offset) for Sk in sensor])
                z_hat = self.calib.measure(pose[:, None, :], m[None], c)
            d2 = mahalanobis_squared(measurement_residual(z[:, :, None, :], z_hat[:, None]),
                                     self.Q)                                  # (B, n, T)
            got = assign_exclusive(-0.5 * d2, d2, "mahalanobis", 1.0, gate).landmark
            for b, s in enumerate(block):
                pick = got[b, :len(assoc[s])]
                new = np.where(pick >= 0, targets[np.maximum(pick, 0)], NO_LANDMARK)
                changed += int(np.count_nonzero(new != assoc[s]))
                assoc[s] = new.astype(assoc[s].dtype)
        return assoc, changed

    def _drop_bound(self, assoc: list[np.ndarray]) -> float:
        """The squared distance beyond which an observation's factor costs the objective more
        than its drop (final re-association (b)): the loss bound of the price of one more drop,
        at the drops of the per-step associations ``assoc``."""
        usable = self.usable_observations()
        dropped, _ = association_counts(_flat(assoc), usable)    # the drops J charges
        volume = measurement_volume(self.params.sensor, self._z_flat()[usable])
        price = drop_price(dropped, self.k, volume, self.params.sensor)
        # Clutter denser than an associated observation's Gaussian peak makes a drop free:
        # the bound would then drop every observation, so there the chi-square gate decides.
        return loss_bound(price, self.params.robust_kernel) if price > 0.0 else math.inf

    def _merges(self, marg: gtsam.Marginals, mean: np.ndarray, cov: np.ndarray,
                live: np.ndarray, assoc: list[np.ndarray]) -> list[tuple[int, int]]:
        """(survivor, merged) pairs of duplicate landmarks (module docstring), each landmark in
        at most one pair, the most similar pairs first.

        mean (M, 2), cov (M, 2, 2): smoothed landmark means and marginals (NaN where gone);
        live (K,): the landmarks in the graph; assoc: the per-step associations."""
        if len(live) < 2:
            return []
        from scipy.spatial import cKDTree

        # Pre-gate: P_ab + P_ba >= -(P_aa + P_bb), so S <= 2 (P_aa + P_bb) and
        # d^T [2 (P_aa + P_bb)]^-1 d <= d^T S^-1 d: no pair that passes is lost. It needs
        # |d|^2 <= gate * 2 (tr P_aa + tr P_bb) <= (max(r_a, r_b))^2, r_a^2 = 4 gate tr P_aa.
        gate = self.merge_gate
        r = np.sqrt(4.0 * gate * np.trace(cov[live], axis1=1, axis2=2))
        tree = cKDTree(mean[live])
        pairs = set()
        for i, near in enumerate(tree.query_ball_point(mean[live], r)):
            pairs.update((min(i, j), max(i, j)) for j in near if j != i)
        if not pairs:
            return []
        ij = np.array(sorted(pairs))
        a, b = live[ij[:, 0]], live[ij[:, 1]]
        bound = mahalanobis_squared(mean[a] - mean[b], 2.0 * (cov[a] + cov[b]))
        keep = (bound <= gate) & ~self.pruned[a] & ~self.pruned[b]
        a, b = a[keep], b[keep]
        if not len(a):
            return []
        steps = _seen_at(assoc)
        found = []
        for x, y in zip(a.tolist(), b.tolist(), strict=True):
            if steps.get(x, set()) & steps.get(y, set()):
                continue              # seen in one step: two landmarks (mutual exclusion)
            try:
                J = marg.jointMarginalCovariance([L(x), L(y)]).fullMatrix()    # (4, 4)
            except GTSAM_ERRORS:
                continue
            S = J[:2, :2] + J[2:, 2:] - J[:2, 2:] - J[2:, :2]
            d2 = float(mahalanobis_squared(mean[x] - mean[y], _sym(S)))
            if d2 <= gate:
                found.append((d2, x, y))
        found.sort()
        used: set[int] = set()
        out = []
        for _, x, y in found:
            if x in used or y in used:
                continue
            used.update((x, y))
            # the survivor: a candidate landmark over a pruned one, then the better observed,
            # then the older
            nx, ny = len(steps.get(x, ())), len(steps.get(y, ()))
            if (self.pruned[x], -nx, x) <= (self.pruned[y], -ny, y):
                out.append((x, y))
            else:
                out.append((y, x))
        return out

    def _moves(self, values: gtsam.Values, marg: gtsam.Marginals, mean: np.ndarray,
               cov: np.ndarray, assoc: list[np.ndarray], touched: np.ndarray) -> int:
        """Moves and drops (module docstring (b), (c)), in place in ``assoc``; returns how many
        observations changed.

        For observation z of step s and candidate landmark m: S = Hx Px Hx^T + Hm Pm Hm^T + Q
        (2, 2) with Px (3, 3) the smoothed marginal of the sensor pose X(s+1) (world frame) and
        Pm (2, 2) the landmark's; with a calibration the calibrated h_c at the smoothed c, and
        Hx Px Hx^T is Hr Prr Hr^T of the smoothed joint of (robot-centre pose, c) (r, r).
        Observations of landmarks in ``touched`` (merged in this round) and steps whose
        observations GTSAM refused are left alone."""
        targets = np.flatnonzero(~self.pruned & ~self.gone)
        targets = targets[~np.isin(targets, touched)]
        if not len(targets):
            return 0
        m = mean[targets]
        Pm = cov[targets]
        changed = 0
        c = None if self.calib is None else values.atVector(CALIBRATION_KEY)
        for s, ids in enumerate(assoc):
            # Only observations of candidate landmarks move. One dropped online was ambiguous
            # (displaced) or refused among its step's observations; one of a pruned landmark
            # started it, outside every gate, and is most likely clutter.
            movable = np.isin(ids, targets)
            if not movable.any() or s in self.failed_steps:
                continue
            z = self.z_history[s][movable]
            cur = ids[movable]
            try:
                Sk = values.atPose2(X(s + 1))
                P = (marg.marginalCovariance(X(s + 1)) if c is None else
                     marg.jointMarginalCovariance([X(s + 1), CALIBRATION_KEY]).fullMatrix())
            except GTSAM_ERRORS:
                continue
            if c is None:
                pose = np.array([Sk.x(), Sk.y(), Sk.theta()])
                W = body_to_world(pose[2])
                Px = W @ P @ W.T
                z_hat, Hx, Hm = measurement_with_jacobians(pose, m, 0.0)   # (T, ...)
            else:
                x = robot_pose(Sk, self.offset)
                W = np.eye(len(P))
                W[:3, :3] = sensor_tangent_to_robot_world(Sk.theta(), self.offset)
                Px = W @ P @ W.T                                  # (r, r) (pose, c)
                Hx, Hm, Hc = self.calib.measurement_jacobians(x, m, c)
                Hx = np.concatenate([Hx, Hc], axis=-1)            # (T, 2, r)
                z_hat = self.calib.measure(x, m, c)
            S = (Hx @ Px @ np.swapaxes(Hx, 1, 2) + Hm @ Pm @ np.swapaxes(Hm, 1, 2) + self.Q)
            dz = measurement_residual(z[:, None, :], z_hat[None])
            d2 = mahalanobis_squared(dz, S)                   # (n, T)
            own = np.searchsorted(targets, cur)
            d2_own = d2[np.arange(len(cur)), own]
            # Hysteresis: an observation its landmark still explains (inside the gate) stays;
            # the others are assigned, under mutual exclusion, among the landmarks that the
            # step's staying observations leave free.
            stays = d2_own <= self.gate
            new = cur.copy()
            taken = np.isin(targets, np.concatenate([ids[~movable], cur[stays]]))
            loose = np.flatnonzero(~stays)
            if len(loose):
                sub = np.where(taken[None, :], np.inf, d2[loose])
                got = assign_exclusive(-0.5 * sub, sub, "mahalanobis", 1.0, self.gate).landmark
                for i, g in zip(loose.tolist(), got.tolist(), strict=True):
                    if g >= 0:
                        new[i] = targets[g]
                    elif d2_own[i] > self.outlier_gate:
                        new[i] = NO_LANDMARK   # no landmark explains it any more: dropped
            changed += int(np.count_nonzero(new != cur))
            ids[movable] = new
        return changed

    def _search_map(self) -> None:
        """The map search (module docstring, "Map search"): moves from the current fixed point,
        the best one kept while it lowers J, then the graph rebuilt from the last one."""
        t0 = time.perf_counter()
        try:
            start = self.isam.calculateEstimate()
        except GTSAM_ERRORS as e:
            self.failures.append(f"map search skipped: {_one_line(e)}")
            return
        rounds = self.params.max_reassociation_rounds
        if not len(self._reported()):
            return                  # a search starts from the reported map
        state = self._settle([ids.copy() for ids in self.assoc_history], start,
                             self._reported(), rounds)
        if state is None:
            self.failures.append("map search skipped: its start could not be re-optimised")
            return
        before = state.objective.total
        first_id = next_id = len(self.tracks)
        moves: dict[str, int] = {"birth": 0, "split": 0, "removal": 0}
        failed_trials = 0
        for _ in range(self.params.max_map_moves):
            best: tuple[float, str, tuple[Any, ...]] | None = None
            for kind, trial in self._map_moves(state, next_id):
                got = self._settle(*trial, MAP_TRIAL_ROUNDS)
                if got is None:
                    failed_trials += 1
                elif best is None or got.objective.total < best[0]:
                    best = (got.objective.total, kind, trial)
            if best is None or best[0] >= state.objective.total:
                break
            kind, trial = best[1], best[2]
            settled = self._settle(*trial, rounds)
            if settled is None:
                self.failures.append(f"map search: a {kind} could not be re-optimised")
                break
            if settled.objective.total >= state.objective.total:
                break
            state = settled
            moves[kind] += 1
            next_id += kind != "removal"
        if failed_trials:
            self.failures.append(f"map search: {failed_trials} moves could not be "
                                 "re-optimised and were not scored")
        self.map_search_info = {
            "births": moves["birth"], "splits": moves["split"], "removals": moves["removal"],
            "objective_before": before, "objective_after": state.objective.total,
            "seconds": time.perf_counter() - t0}
        if not any(moves.values()):
            return
        used = self._rebuild_from(state.assoc, state.values, "the map search")
        if used is None:            # the graph is the one before the search: nothing was kept
            self.map_search_info.update(births=0, splits=0, removals=0,
                                        objective_after=before)
            return
        grown = next_id - first_id
        self._grow(grown)
        # the new landmarks' cached means and marginals until the cache below refreshes them
        # (NaN marginals if it fails: the batch solve still runs from the sound graph)
        self.lm_mean = np.concatenate(
            [self.lm_mean, np.array([state.values.atPoint2(L(j)) if j in used else [np.nan] * 2
                                     for j in range(first_id, next_id)]).reshape(-1, 2)])
        self.lm_cov = np.concatenate([self.lm_cov, np.full((grown, 2, 2), np.nan)])
        # a removed landmark is left without observations: _adopt makes it gone
        self._adopt(state.assoc, used, "the map search", refresh=False)
        try:
            self._cache_rebuilt()
        except GTSAM_ERRORS as e:
            self.failures.append(f"cache after the map search: {_one_line(e)}")
            return
        if self.online:
            self.online[-1] = robot_pose(self.S, self.offset)

    def _settle(self, assoc: list[np.ndarray], values: gtsam.Values, targets: np.ndarray,
                rounds: int) -> _SearchState | None:
        """Rounds of (re-associate every observation with ``targets`` at ``values``,
        re-optimise), at most ``rounds``, to a fixed point; None when GTSAM fails."""
        try:
            for _ in range(rounds):
                assoc, changed = self._reassociation_pass(values, targets, assoc)
                graph, used = self._graph_from(assoc)
                values = _optimise(graph, self._initial(values, used), REVISION_ITERATIONS)
                targets = targets[np.isin(targets, list(used))]
                if not changed:
                    break
            return _SearchState(assoc, values, targets, self._objective_at(graph, values, assoc))
        except GTSAM_ERRORS:
            return None

    def _map_moves(self, state: _SearchState, new_id: int
                   ) -> Iterator[tuple[str, tuple[list[np.ndarray], gtsam.Values, np.ndarray]]]:
        """The moves from ``state`` (``estimators/map_search.py``): (kind, (associations,
        values, targets)) to settle; a new landmark takes the id ``new_id``."""
        values, targets = state.values, state.targets
        flat = np.concatenate(state.assoc)
        steps = self._obs_step()
        z = self._z_flat()
        if self.calib is not None:  # h_c^-1: the nominal inverse of the corrected observation
            z = self.calib.true_observations(z, values.atVector(CALIBRATION_KEY))
        points = inverse_measurement(self._trajectory(values)[steps], z, self.offset)  # (N, 2)
        sigma = self.params.sensor.sigma_range
        refused = np.isin(steps, list(self.failed_steps))
        free = np.flatnonzero(self.usable_observations() & (flat < 0) & ~refused)
        born = free[densest_cluster(points[free], steps[free], BIRTH_RADIUS * sigma,
                                    MAP_MIN_OBSERVATIONS)]
        if len(born):
            yield "birth", (self._assigned(state.assoc, born, new_id),
                            _with_point(values, new_id, points[born].mean(axis=0)),
                            np.append(targets, new_id))
        splits = []
        for j in targets.tolist():
            mine = np.flatnonzero(flat == j)
            half = split_in_two(points[mine], MAP_MIN_OBSERVATIONS)
            if half is not None:
                splits.append((-split_gain(points[mine], half), j, mine, half))
        for _, j, mine, half in sorted(splits, key=lambda c: c[0])[:MAP_MOVES_PER_KIND]:
            moved = _with_point(values, new_id, points[mine[half]].mean(axis=0))
            moved.update(L(j), gtsam.Point2(*points[mine[~half]].mean(axis=0)))
            yield "split", (self._assigned(state.assoc, mine[half], new_id), moved,
                            np.append(targets, new_id))
        positions = np.array([values.atPoint2(L(int(j))) for j in targets]).reshape(-1, 2)
        for i in removal_candidates(positions, REMOVAL_RADIUS * sigma)[:MAP_MOVES_PER_KIND]:
            yield "removal", (state.assoc, values, np.delete(targets, int(i)))

    def _assigned(self, assoc: list[np.ndarray], flat: np.ndarray, j: int) -> list[np.ndarray]:
        """A copy of the per-step ``assoc`` with the observations at flat indices ``flat``
        given landmark ``j``."""
        out = [ids.copy() for ids in assoc]
        start = np.concatenate([[0], np.cumsum([len(ids) for ids in assoc])])
        for i in np.asarray(flat).tolist():
            s = int(np.searchsorted(start, i, side="right")) - 1
            out[s][i - start[s]] = j
        return out

    def _rebuild_from(self, assoc: list[np.ndarray], values: gtsam.Values,
                      what: str = "revision") -> set[int] | None:
        """The graph of the odometry, the prior and one factor per associated observation of
        ``assoc``, re-optimised by Levenberg-Marquardt from ``values`` and loaded into a fresh
        iSAM2; returns the landmarks it holds (None, nothing changed, when GTSAM fails; the
        failure recorded as ``what``'s)."""
        graph, used = self._graph_from(assoc)
        try:
            result = _optimise(graph, self._initial(values, used), REVISION_ITERATIONS)
            isam = gtsam.ISAM2(self.isam_params)
            isam.update(graph, result, [], self._root_ordering(self.k)[0])
        except GTSAM_ERRORS as e:
            self.failures.append(f"{what} after step {len(assoc) - 1} not applied: "
                                 f"{_one_line(e)}")
            return None
        self.isam, self.graph = isam, graph
        return used

    def _graph_from(self, assoc: list[np.ndarray]) -> tuple[gtsam.NonlinearFactorGraph, set[int]]:
        """(the prior and odometry factors of the graph with one observation factor per
        associated observation of ``assoc``, the landmarks it holds)."""
        graph = gtsam.NonlinearFactorGraph()
        for i in range(self.graph.size()):
            f = self.graph.at(i)
            if not _is_observation(f):
                graph.add(f)
        used: set[int] = set()
        for s, ids in enumerate(assoc):
            z = self.z_history[s]
            for i in np.flatnonzero(ids >= 0):
                j = int(ids[i])
                graph.add(self._observation_factor(X(s + 1), L(j), z[i]))
                used.add(j)
        return graph, used

    def _initial(self, values: gtsam.Values, used: set[int]) -> gtsam.Values:
        """The poses, the landmarks ``used`` and the calibration of ``values``: the start of
        a re-optimisation."""
        init = gtsam.Values()
        for i in range(self.k + 1):
            init.insert(X(i), values.atPose2(X(i)))
        for j in sorted(used):
            init.insert(L(j), values.atPoint2(L(j)))
        if self.calib is not None:
            init.insert(CALIBRATION_KEY, values.atVector(CALIBRATION_KEY))
        return init

    def _revised_count(self, assoc: np.ndarray) -> int:
        """Observations whose final landmark differs from the one ``correct`` returned (a merged
        id read as its survivor: a merge alone revises nothing)."""
        if not self.online_history:
            return 0
        online = np.concatenate(self.online_history)
        mapped = np.where(online >= 0, self.alias[np.maximum(online, 0)], online) \
            if len(self.alias) else online
        return int(np.count_nonzero(mapped != assoc))


@dataclass
class _SearchState:
    """A fixed point of the map search: per-step associations, the values at the optimum of
    their graph, the landmarks observations may go to, and J there."""

    assoc: list[np.ndarray]
    values: gtsam.Values
    targets: np.ndarray
    objective: Objective


def _with_point(values: gtsam.Values, j: int, point: np.ndarray) -> gtsam.Values:
    """A copy of ``values`` with landmark ``j`` at ``point`` (2,)."""
    out = gtsam.Values(values)
    if out.exists(L(j)):
        out.update(L(j), gtsam.Point2(*point))
    else:
        out.insert(L(j), gtsam.Point2(*point))
    return out


def _optimise(graph: gtsam.NonlinearFactorGraph, init: gtsam.Values,
              iterations: int | None = None) -> gtsam.Values:
    """Levenberg-Marquardt from ``init``, at most ``iterations`` iterations (None: GTSAM's
    default, to convergence)."""
    lm = gtsam.LevenbergMarquardtParams()
    if iterations is not None:
        lm.setMaxIterations(iterations)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()


def _seen_at(assoc: list[np.ndarray]) -> dict[int, set[int]]:
    """Landmark id -> the steps whose observations are associated with it (two landmarks seen
    in one step are two: mutual exclusion)."""
    steps: dict[int, set[int]] = {}
    for s, ids in enumerate(assoc):
        for j in ids[ids >= 0].tolist():
            steps.setdefault(j, set()).add(s)
    return steps


def _flat(assoc: list[np.ndarray]) -> np.ndarray:
    """(N,) the per-step associations ``assoc`` as one sequence, in observation order."""
    return np.concatenate(assoc) if assoc else np.zeros(0, dtype=int)


def _counts(assoc: list[np.ndarray], M: int) -> np.ndarray:
    """(M,) the number of observations associated with each landmark."""
    ids = _flat(assoc)
    return np.bincount(ids[ids >= 0], minlength=M)[:M]


def _one_line(e: BaseException) -> str:
    """A GTSAM message on one line, without its generic explanation."""
    text = " ".join(str(e).split()).split(" Thrown when")[0]
    return text[:200] or type(e).__name__
