"""Typed parameters, one type per estimator, built from a log's constants plus overrides.

Every estimator takes one parameter object (scikit-learn style: given once, in the constructor).
The common fields live in :class:`EstimatorParams`; each estimator's own fields live in its
subclass (:class:`FastSLAMParams`, :class:`GtsamParams`, ...), which the registry names next to
the estimator class. The same types are the schema of a run configuration's ``[params]`` (the
common fields) and ``[estimators.<name>]`` tables: each field's type carries its allowed range
(``estimators/fields.py``), unknown keys are errors.

The log-derived fields (``motion``, ``sensor``, ``start_pose``, ``start_cov``) are filled by
:meth:`EstimatorParams.from_log`; a configuration table never sets them (``[sensor]`` and
``[motion]`` override the log's constants for every estimator instead).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, Field, ValidationError, model_validator

from .calibration import PARAMETERS, CalibrationError, check_observability
from .fields import (
    STRICT,
    Count,
    Name,
    NonNegative,
    OpenProbability,
    Positive,
    Probability,
    Sigma,
    describe,
    error_at,
)
from .models import MotionModel, RangeBearingSensor

# The lecture's minimum correspondence likelihood (IKG Lego log; range sigma 200 mm, bearing sigma
# 15 deg). It is the density of N(0, Q) at a squared Mahalanobis distance of 2.2, i.e. on the 67 %
# contour: it rejects a third of the true matches when the noise model is accurate, and works on the
# Lego log because the real noise there is far below the assumed one.
LECTURE_MIN_LIKELIHOOD = 0.001
DEFAULT_GATE_PROBABILITY = 0.99
# A particle set of more than this many particles is a typo, not an experiment: 10^6 particles
# with a handful of landmarks already need gigabytes.
MAX_PARTICLES = 1_000_000

Association = Literal["likelihood", "mahalanobis"]
# The joint criterion of the Gaussian estimators, which hold the joint covariance it needs.
JointAssociation = Literal["likelihood", "mahalanobis", "jcbb"]
# What JCBB maximises (estimators/jcbb.py): the hypothesis' likelihood ratio against
# min_likelihood as the density of an observation that is none of the landmarks, or the number
# of pairings (Neira & Tardos' rule, which has no such density).
JCBBObjective = Literal["likelihood", "pairings"]
JCBBOrder = Literal["given", "fewest_candidates"]
Assignment = Literal["exclusive", "sequential"]
Resampling = Literal["systematic", "multinomial", "stratified", "residual"]
# FastSLAM 1.0's correction and resampling gather: numba's compiled per-particle loops
# (fastslam/kernel.py) or the vectorised numpy path they are tested against.
Kernel = Literal["numba", "numpy"]


def equivalent_min_likelihood(sensor: RangeBearingSensor,
                              probability: float = DEFAULT_GATE_PROBABILITY) -> float:
    """The minimum correspondence likelihood for logs that bring none: the density of N(0, Q) on
    its ``probability`` contour. For 2 degrees of freedom exp(-d^2 / 2) = 1 - p on that contour,
    so the threshold is (1 - p) / (2 pi sigma_r sigma_b), in 1 / (length unit * rad) whatever the
    unit; with p = 0.99 a measurement is taken as a new landmark only where the chi-square gate of
    the same probability would reject it (for S = Q)."""
    return (1.0 - probability) / (2.0 * math.pi * sensor.sigma_range * sensor.sigma_bearing)


class EstimatorParams(BaseModel):
    """The fields every estimator has. Frozen: built once (:meth:`from_log`), never mutated.

    motion, sensor: the shared models with the noise constants the estimator assumes.
    start_pose (3,), start_cov (3, 3): the prior on the first pose (robot centre).
    association: "likelihood" (maximum likelihood above ``min_likelihood``) or "mahalanobis"
        (nearest landmark in Mahalanobis distance inside the chi-square gate ``gate_probability``).
    min_likelihood: minimum correspondence likelihood (density, in 1 / (length unit * rad));
        None in a configuration means the log's own value, else the 99 % contour rule
        (:func:`equivalent_min_likelihood`).
    assignment: "exclusive" (within a step no two observations go to the same landmark; an
        assignment over the step's observations, ``estimators.association.assign_exclusive``)
        or "sequential" (each observation decided alone, in order: the IKG reference's rule).
    existence_counters: the lecture's landmark management (``estimators/landmarks.py``): prune
        landmarks whose existence counter falls below 0.
    track_confirmation: (k, n) for M-of-N track initiation: a new landmark is tentative until
        associated in k of its next n chances, dropped when it cannot make it, and not reported
        while tentative (``estimators/landmarks.py``); None: every landmark counts at once.
    outlier_probability: refuse an update whose NIS exceeds the chi-square(2) quantile of this
        probability, also when the association is given (oracle runs); None: no such gate.
    calibrate: the calibration parameters estimated with the path and the map
        (``estimators/calibration.py``: names, models, the observability rule); empty: none.
        An estimator that cannot estimate them ignores them.
    calibration_sigmas: {name: sigma} overriding the default prior sigma of a parameter in
        ``calibrate`` (a scale's sigma is a fraction; the range offset's in the length unit, the
        bearing offset's in rad).
    """

    model_config = STRICT
    # fields a log provides, never a configuration table
    LOG_FIELDS: ClassVar[tuple[str, ...]] = ("motion", "sensor", "start_pose", "start_cov")

    motion: MotionModel | None = Field(default=None, description="motion model (from the log)")
    sensor: RangeBearingSensor | None = Field(default=None, description="sensor (from the log)")
    start_pose: np.ndarray | None = Field(default=None, description="(3,) start pose (from the log)")
    start_cov: np.ndarray | None = Field(default=None, description="(3, 3) its covariance")
    association: Association = Field(default="likelihood", description="association criterion")
    min_likelihood: Positive | None = Field(
        default=None, description="minimum correspondence likelihood, 1 / (length unit * rad)")
    gate_probability: OpenProbability = Field(
        default=DEFAULT_GATE_PROBABILITY, description="chi-square gate probability, in (0, 1)")
    assignment: Assignment = Field(default="exclusive",
                                   description="mutual exclusion within a step, or one by one")
    existence_counters: bool = Field(default=True, description="prune by existence counters")
    track_confirmation: tuple[Count, Count] | None = Field(
        default=None, description="(k, n): confirmed after k associations in n chances")
    outlier_probability: OpenProbability | None = Field(
        default=None, description="refuse updates beyond this chi-square(2) quantile")
    calibrate: list[Name] = Field(default_factory=list,
                                  description="calibration parameters to estimate")
    calibration_sigmas: dict[str, Sigma] = Field(default_factory=dict,
                                                 description="prior sigmas of calibrate's names")

    # Whether the estimator estimates ``calibrate`` (the common table's schema allows it; an
    # estimator type that cannot refuses it rather than ignoring it).
    ESTIMATES_CALIBRATION: ClassVar[bool] = True

    @model_validator(mode="after")
    def _calibration_well_posed(self) -> EstimatorParams:
        if self.calibrate and not self.ESTIMATES_CALIBRATION:
            raise error_at("calibrate", "this estimator does not estimate a calibration "
                           "(EKF-SLAM and the GTSAM smoother do): set calibrate (from [params] "
                           "or this estimator's table) under [estimators.ekf] or "
                           "[estimators.gtsam] only")
        for name in self.calibrate:
            if name not in PARAMETERS:
                raise error_at("calibrate", f"unknown calibration parameter {name!r}; known: "
                               f"{', '.join(PARAMETERS)}")
        for name in self.calibration_sigmas:
            if name not in self.calibrate:
                raise error_at("calibration_sigmas", f"{name!r} is not in calibrate")
        if self.calibrate and self.motion is not None:
            try:
                check_observability(self.calibrate, self.motion, self.calibration_sigmas)
            except CalibrationError as exc:
                raise error_at(exc.key, str(exc)) from None
        return self

    @model_validator(mode="after")
    def _confirmation_in_order(self) -> EstimatorParams:
        c = self.track_confirmation
        if c is not None and c[0] > c[1]:
            raise ValueError(f"track_confirmation (k, n) needs k <= n, got {list(c)}")
        return self

    @model_validator(mode="after")
    def _threshold_from_the_sensor(self) -> EstimatorParams:
        # Built without a log's threshold: the 99 % contour rule of the sensor's noise.
        if self.min_likelihood is None and self.sensor is not None:
            object.__setattr__(self, "min_likelihood", equivalent_min_likelihood(self.sensor))
        return self

    @classmethod
    def config_fields(cls) -> list[str]:
        """The fields a configuration table may set (all but the log-derived ones)."""
        return [f for f in cls.model_fields if f not in cls.LOG_FIELDS]

    @classmethod
    def uses_particles(cls) -> bool:
        return "particles" in cls.model_fields

    @classmethod
    def from_log(cls, log: Any, **overrides: Any) -> EstimatorParams:
        """Parameters from a :class:`comparisons.logs.Log`'s constants, then ``overrides``."""
        start_pose = log.start_pose if log.start_pose is not None else np.zeros(3)
        start_cov = log.start_cov if log.start_cov is not None else np.diag([1e-9, 1e-9, 1e-12])
        min_lik = log.min_likelihood
        if min_lik is None:
            min_lik = equivalent_min_likelihood(log.sensor)
        values = {"motion": log.motion, "sensor": log.sensor,
                  "start_pose": np.asarray(start_pose, dtype=float),
                  "start_cov": np.asarray(start_cov, dtype=float), "min_likelihood": min_lik}
        return cls.model_validate({**values, **overrides})

    def memory_bytes(self, steps: int, observations: int, landmarks: int) -> int:
        """A generous estimate of the memory the estimator needs on a log of ``steps`` steps,
        ``observations`` observations and about ``landmarks`` landmarks (what it stores per
        step, per observation and per landmark). Checked before a run starts."""
        # a pose and its covariance per step, a few numbers per observation, and a dense
        # covariance over the whole map (the EKF's), whichever estimator this is
        state = 3 + 2 * landmarks
        return 8 * (12 * steps + 8 * observations + state * state)

    def replace(self, **overrides: Any) -> EstimatorParams:
        """A copy with ``overrides``, validated like any input (unknown names are errors)."""
        return type(self).model_validate({**self.__dict__, **overrides})

    def to_dict(self) -> dict[str, Any]:
        """A plain view (models as their dicts, arrays as lists) for the effective configuration
        written with results."""
        out: dict[str, Any] = {}
        for name in type(self).model_fields:
            v = getattr(self, name)
            if hasattr(v, "to_dict"):
                v = v.to_dict()
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, list):
                v = [x.model_dump(mode="json", exclude_none=True) if isinstance(x, BaseModel)
                     else x for x in v]
            out[name] = v
        return out


class DeadReckoningParams(EstimatorParams):
    """Dead reckoning integrates the controls: it reads only motion, start_pose and start_cov."""

    ESTIMATES_CALIBRATION: ClassVar[bool] = False


class EKFParams(EstimatorParams):
    """EKF-SLAM (filterpy).

    association: also "jcbb": the joint compatibility branch and bound over a step's
        observations (``estimators/jcbb.py``), with the filter's full joint covariance.
    jcbb_max_nodes: the search's node budget (the best hypothesis so far is kept when hit).
    jcbb_order: the order in which JCBB decides a step's observations, "given" or
        "fewest_candidates" (``estimators/jcbb.py``, "Order"; under the node budget the
        order decides what the search reaches).
    jcbb_objective: "likelihood" (the jointly compatible hypothesis of largest likelihood ratio
        against ``min_likelihood``, the density of an observation of none of the candidates:
        clutter or an unmapped landmark) or "pairings" (the most pairings, then the smallest
        joint NIS: Neira & Tardos' rule).
    prefilter: skip landmarks that a cheap lower bound of the distance already rules out (from 64
        landmarks on; the same associations). The per-observation diagnostics
        ``best_log_likelihood`` and ``best_mahalanobis2`` are then the best over the step's
        candidates that pass (in "sequential" mode the observation's own; NaN where it has
        none), and ``candidates`` counts each observation's.
    """

    association: JointAssociation = Field(default="likelihood", description="association")
    jcbb_max_nodes: Count = Field(default=10_000, le=10_000_000, description="JCBB node budget")
    jcbb_objective: JCBBObjective = Field(default="likelihood", description="what JCBB maximises")
    jcbb_order: JCBBOrder = Field(default="given", description="JCBB's observation order")
    prefilter: bool = Field(default=True, description="cheap candidate pre-gate")


class FastSLAMParams(EstimatorParams):
    """FastSLAM's particle set.

    particles: number of particles P.
    resampling: "systematic", "stratified", "multinomial" or "residual".
    resample_threshold: resample when N_eff / P falls below it (1.0: every step; 0: never).
    initial_capacity: landmark slots per particle allocated at the start (the arrays grow).
    record_updates: keep every landmark EKF update, for the replay through filterpy.
    kernel: "numba" (the default: compiled loops over particles and landmarks,
        ``fastslam/kernel.py``; on the Lego log two to five times faster than numpy from 25 to
        10 000 particles) or "numpy" (the vectorised reference; the same numbers to round-off).
    """

    particles: Count = Field(default=25, le=MAX_PARTICLES, description="number of particles")
    resampling: Resampling = Field(default="systematic", description="resampling scheme")
    resample_threshold: Probability = Field(default=1.0, description="N_eff / P threshold")
    initial_capacity: Count = Field(default=8, le=100_000, description="landmark slots at start")
    record_updates: bool = Field(default=False, description="keep every landmark EKF update")
    kernel: Kernel = Field(default="numba", description="correction kernel: numba or numpy")

    ESTIMATES_CALIBRATION: ClassVar[bool] = False   # no particle carries a calibration

    def memory_bytes(self, steps: int, observations: int, landmarks: int) -> int:
        # Per particle: ~25 numbers per landmark slot (mean, covariance, counters, ids and the
        # step cache's planes), with slots doubling as the map grows; per step its pose and
        # ancestor (the ancestry history); per observation its chosen landmark.
        slots = 2 * max(self.initial_capacity, landmarks)
        per_particle = 8 * (25 * slots + 4 * steps) + 4 * observations
        return self.particles * per_particle + super().memory_bytes(steps, observations, 0)


class FastSLAM2Params(FastSLAMParams):
    """FastSLAM 2.0 has FastSLAM 1.0's particle set; its own type keeps its configuration table
    (``[estimators.fastslam2]``) apart from 1.0's. Its proposal and weights have no compiled
    kernel: ``kernel`` is "numpy" only."""

    kernel: Literal["numpy"] = Field(default="numpy", description="correction kernel: numpy")


class AssociationHypothesis(BaseModel):
    """One alternative association setting of the multi-hypothesis smoother
    (``GtsamParams.hypotheses``; ``estimators/gtsam_hypotheses.py``). A field it sets replaces
    the smoother's own; ``track_confirmation = "none"`` switches the confirmation off (TOML has
    no null)."""

    model_config = STRICT

    # Association fields only: the hypotheses share every noise model and gate, so that their
    # objectives are the same function of their associations.
    association: JointAssociation | None = Field(default=None, description="association")
    jcbb_objective: JCBBObjective | None = Field(default=None, description="what JCBB maximises")
    track_confirmation: tuple[Count, Count] | Literal["none"] | None = Field(
        default=None, description="(k, n) M-of-N confirmation, or \"none\"")

    def overrides(self) -> dict[str, Any]:
        """The fields it sets, as overrides of a :class:`GtsamParams`."""
        out = {k: getattr(self, k) for k in type(self).model_fields
               if getattr(self, k) is not None}
        if out.get("track_confirmation") == "none":
            out["track_confirmation"] = None
        return out

    def label(self) -> str:
        return " ".join(f"{k}={getattr(self, k)}" for k in type(self).model_fields
                        if getattr(self, k) is not None) or "as given"


class GtsamParams(EstimatorParams):
    """The GTSAM smoother (``estimators/gtsam_smoother.py`` explains each setting).

    association, jcbb_max_nodes, jcbb_objective, jcbb_order: as for EKF-SLAM ("jcbb" on the
        joint marginal of the pose and the candidate landmarks).
    robust_kernel: Huber threshold, in sigmas of the whitened error, on the observation factors
        (None: plain Gaussian factors).
    odometry_floor: (f_xy, f_theta) added to the odometry sigmas, in the log's length unit and
        radians (None: a small fraction of the sensor sigmas).
    prefilter: skip landmarks that a cheap lower bound of the distance already rules out.
    relinearize_threshold: iSAM2's relinearisation threshold, in sensor sigmas.
    relinearize_skip: iSAM2 relinearises every this many updates.
    final_covariances: compute the smoothed poses' marginals at the end.
    revise: revise past associations against the smoothed estimate (module docstring of
        ``estimators/gtsam_smoother.py``, "Revision"): merge duplicate landmarks, move
        observations to the landmark that now explains them best, drop those beyond the
        outlier gate; then rebuild the graph and re-optimise.
    revise_every: revise after every this many steps (and always once at the end, before the
        batch solve); None: only at the end.
    merge_probability: p of the 2-dof chi-square test on the difference of two landmarks
        (their joint marginal) that decides a merge.
    max_revision_rounds: rounds of (decide, rebuild, re-optimise) per revision at most; a
        revision stops earlier at a fixed point (a round that changes nothing).
    reassociate: at the end, after any revision and before the batch solve, associate every
        observation again with the smoothed estimate (module docstring of
        ``estimators/gtsam_smoother.py``, "Final re-association"): the nearest reported
        landmark under mutual exclusion, then rebuild the graph and re-optimise, in rounds.
    reassociate_probability: p of the chi-square(2) gate of the final re-association, on
        dz^T Q^-1 dz (None: no chi-square gate; a step's observations still take distinct
        landmarks). The objective's price of a drop bounds the gate as well (module docstring
        of ``estimators/gtsam_smoother.py``, "Final re-association" (b)).
    max_reassociation_rounds: rounds of the final re-association at most; it stops earlier at
        a fixed point.
    loop_closure: close loops by map matching (module docstring of
        ``estimators/gtsam_smoother.py``, "Loop closure"): landmarks first observed in the last
        ``loop_closure_window`` steps matched against the older ones under one rigid motion,
        checked after every ``loop_closure_every`` steps and at the end; a match of at least
        ``loop_closure_matches`` pairs merges them and re-optimises.
    loop_closure_tolerance: largest distance of a matched pair after the motion, in sensor
        range sigmas.
    loop_closure_shift: largest distance the motion may move a landmark, in the log's length
        unit; required with ``loop_closure``.
    loop_closure_false_alarms: a match is applied only when the expected number of matches
        with as many pairs by chance (``estimators/map_matching.py``) is at most this.
    map_search: at the end, after the final re-association (``reassociate`` is required),
        remove, split and start landmarks while that lowers the penalised objective (module docstring of
        ``estimators/gtsam_smoother.py``, "Map search"); oracle runs never search.
    max_map_moves: moves the map search keeps at most.
    hypotheses: alternative association settings (:class:`AssociationHypothesis`), each run
        as a smoother of its own next to the one these parameters describe; ``finish`` reports
        the one of lowest penalised objective (``estimators/gtsam_hypotheses.py``). Empty: one
        smoother.
    """

    association: JointAssociation = Field(default="likelihood", description="association")
    jcbb_max_nodes: Count = Field(default=10_000, le=10_000_000, description="JCBB node budget")
    jcbb_objective: JCBBObjective = Field(default="likelihood", description="what JCBB maximises")
    jcbb_order: JCBBOrder = Field(default="given", description="JCBB's observation order")
    robust_kernel: Positive | None = Field(default=None, description="Huber threshold (sigmas)")
    odometry_floor: tuple[Positive, Positive] | None = Field(
        default=None, description="(f_xy, f_theta) odometry sigma floor")
    prefilter: bool = Field(default=True, description="cheap candidate pre-gate")
    relinearize_threshold: NonNegative = Field(default=0.01, description="iSAM2, in sensor sigmas")
    relinearize_skip: Count = Field(default=10, description="iSAM2 relinearisation period")
    final_covariances: bool = Field(default=True, description="marginals of the smoothed poses")
    revise: bool = Field(default=False, description="revise past associations (merge, move)")
    revise_every: Count | None = Field(default=100, description="revision period, in steps")
    merge_probability: OpenProbability = Field(default=0.99,
                                               description="chi-square(2) merge test probability")
    max_revision_rounds: Count = Field(default=3, le=100, description="revision rounds at most")
    reassociate: bool = Field(default=False, description="re-associate everything at the end")
    reassociate_probability: OpenProbability | None = Field(
        default=0.9999, description="chi-square(2) gate of the final re-association")
    max_reassociation_rounds: Count = Field(default=20, le=100,
                                            description="final re-association rounds at most")
    loop_closure: bool = Field(default=False, description="close loops by map matching")
    loop_closure_every: Count = Field(default=25, description="loop-closure check period, steps")
    loop_closure_window: Count = Field(default=300,
                                       description="steps whose landmarks are young")
    loop_closure_matches: Count = Field(default=5, ge=3, description="pairs a match needs")
    loop_closure_tolerance: Positive = Field(default=2.0,
                                             description="pair distance, sensor range sigmas")
    loop_closure_shift: Positive | None = Field(default=None,
                                                description="largest move (length unit)")
    loop_closure_false_alarms: Positive = Field(
        default=1.0, description="largest expected number of chance matches a match may have")
    map_search: bool = Field(default=False, description="search the map's landmarks by J")
    max_map_moves: Count = Field(default=30, le=1000, description="map-search moves at most")
    hypotheses: list[AssociationHypothesis] = Field(
        default_factory=list, max_length=16,
        description="alternative association settings, the best kept at the end")

    @model_validator(mode="after")
    def _loop_closure_bounded(self) -> GtsamParams:
        # Unbounded, far displacements of a small constellation match by chance somewhere in a
        # large map (on Victoria Park rotations of 110-170 deg by 160-280 m): how far the
        # drift can move the map is the log's to say.
        if self.loop_closure and self.loop_closure_shift is None:
            raise error_at("loop_closure_shift", "loop_closure needs loop_closure_shift, the "
                           "largest distance (log's length unit) a loop closure may move a "
                           "landmark")
        return self

    @model_validator(mode="after")
    def _map_search_reassociates(self) -> GtsamParams:
        # The search starts from the final re-association's fixed point and settles each move
        # with its rounds: without it the start would be a different estimate than the one a
        # run without the search reports.
        if self.map_search and not self.reassociate:
            raise error_at("map_search", "map_search needs reassociate = true (the search "
                           "starts from the final re-association's fixed point)")
        return self

    @model_validator(mode="after")
    def _hypotheses_valid(self) -> GtsamParams:
        # Each alternative must be a valid setting itself (for example k <= n of its
        # confirmation): said at the configuration, not when the run starts.
        fields = list(AssociationHypothesis.model_fields)
        seen = [tuple(getattr(self, f) for f in fields)]
        for i, h in enumerate(self.hypotheses):
            try:
                alternative = self.replace(hypotheses=[], **h.overrides())
            except ValidationError as exc:
                raise error_at(("hypotheses", i), describe(exc.errors()[0])) from None
            setting = tuple(getattr(alternative, f) for f in fields)
            if setting in seen:     # it would run an identical smoother again, at full cost
                raise error_at(("hypotheses", i), "the same association setting as the "
                               + ("smoother's own" if setting == seen[0] else
                                  f"entry {seen.index(setting) - 1}"))
            seen.append(setting)
        return self
