"""The multi-hypothesis smoother: several association settings side by side, the MAP kept.

A smoother's online association is one path through a search space with many local optima: on
a real log, settings that differ only in the association rule (nearest neighbour or JCBB, with
or without track confirmation) end at fixed points whose ATE differs by a factor of 5-16 (MRCLAM
dataset 6, data/configs/README.md), and no single setting is best on every log. What a
smoother can do, and a filter cannot, is compare the candidates afterwards under one model.
With ``GtsamParams.hypotheses`` the estimator runs one
:class:`estimators.gtsam_smoother.GtsamSmoother` for its own parameters (hypothesis 0) and one
per alternative setting (hypothesis h, its fields replacing the own ones), on the same steps;
each finishes as it would alone (revision, final re-association, batch solve), and ``finish``
reports the one of lowest penalised objective::

    J = E + c_drop * n_dropped + ln(N) * n_landmarks - (D ln p + M ln(1 - p))

* E: the graph's error at the batch optimum (GTSAM's 0.5 * sum of whitened squared errors, robust
  loss included). A hypothesis sets association fields only (:class:`AssociationHypothesis`):
  every one shares the noise models, gates, prior and odometry, so the E of different
  hypotheses are the same function of their associations;
* c_drop (:func:`drop_charge`): what an accepted observation costs at the edge of the gate that
  decides last, for each of the n_dropped usable observations a hypothesis leaves without a
  factor (otherwise dropping everything hard would be the cheapest explanation);
* ln(N) per landmark, N the log's usable observations: the Bayesian information criterion's
  (k / 2) ln N for the k = 2 coordinates a landmark adds, in E's units (a negative
  log-likelihood). Without it, splitting a landmark into two always lowers E: each copy
  absorbs the residuals of the viewpoints it is seen from. The landmarks counted are those
  holding an observation in the final sequence, tentative and pruned ones included (their
  factors are in E);
* the detection events (:func:`detection_charge`) of the same landmarks, at their batch
  positions: every (step, landmark) where the landmark lies in the sensor's field of view from
  the step's smoothed pose (the nominal sensor model), or is observed there, is a chance; D of
  them are detections, M misses, and p = D / (D + M) the one detection probability that
  explains them best. A map that splits a landmark into duplicates, or keeps a
  landmark made of false detections, has chances it rarely takes: it pays for its misses. E
  and the landmark charge alone prefer such maps under clutter (an extra landmark absorbs false
  detections for less than dropping them costs).

The online estimate (``correct``'s associations, ``estimate``; the metrics "ATE online", NIS,
new landmarks) is hypothesis 0's: which hypothesis wins is known only at the end. The final
trajectory, map and association sequence are the kept hypothesis', and so is
``info["revised_associations"]``, counted against that hypothesis' own online decisions. Each
hypothesis costs what a smoother costs. Oracle runs (``correct_known``) use hypothesis 0 alone:
the associations are given.

``info["hypothesis"]`` is the index kept (0 = the estimator's own settings, h = the h-th entry
of ``hypotheses``), ``info["hypothesis_objectives"]`` every J (None for a failed one),
``info["hypothesis_labels"]`` their settings. A hypothesis whose finish fails is never kept
unless every one fails (then hypothesis 0's result, with its status); an alternative that
raises ends alone (``info["hypothesis_failures"]``), while hypothesis 0's errors are the
estimator's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .association import chi2_gate
from .base import Estimate, Estimator, FinalEstimate, StepAssociations
from .gtsam_smoother import GtsamSmoother
from .models import RangeBearingSensor, expected_measurement
from .params import EstimatorParams, GtsamParams


def drop_charge(params: EstimatorParams) -> float:
    """What an accepted observation costs at the edge of the gate that decides the final
    associations: the loss at the whitened distance d = sqrt(chi2(2, p)), d^2 / 2, or with a
    Huber kernel of threshold k < d, k d - k^2 / 2 (GTSAM's Huber loss). p is
    ``reassociate_probability`` when the final re-association runs with a gate (it decides every
    observation last), otherwise ``gate_probability``."""
    p = params.gate_probability
    if getattr(params, "reassociate", False) and params.reassociate_probability is not None:
        p = params.reassociate_probability
    d = math.sqrt(chi2_gate(p))
    k = getattr(params, "robust_kernel", None)
    return 0.5 * d * d if k is None or d <= k else k * d - 0.5 * k * k


def association_counts(associations: np.ndarray, usable: np.ndarray) -> tuple[int, int]:
    """(usable observations left without a landmark, landmarks holding an observation) of an
    association sequence (N,) of landmark ids (< 0: none), ``usable`` (N,) the observations an
    association can use."""
    assoc = np.asarray(associations)
    return (int(np.count_nonzero(usable & (assoc < 0))),
            len(np.unique(assoc[assoc >= 0])))


def penalised_objective(error: float, dropped: int, landmarks: int, observations: int,
                        params: EstimatorParams) -> float:
    """J of the module docstring: the batch error plus the charges for dropped observations and
    for landmarks (ln of the number of usable observations each)."""
    return error + drop_charge(params) * dropped + math.log(max(observations, 1)) * landmarks


def detection_charge(trajectory: np.ndarray, landmarks: np.ndarray, landmark_ids: np.ndarray,
                     obs_step: np.ndarray, associations: np.ndarray,
                     sensor: RangeBearingSensor) -> float:
    """-ln of the detection events' likelihood at its maximum: over every (step, landmark) of
    the map that is a chance (the landmark in the field of view from the step's pose, or
    observed there), D detections and M misses with one detection probability p = D / (D + M),
    -(D ln p + M ln(1 - p)). trajectory (T, 3) robot-centre poses, landmarks (L, 2) with ids
    (L,), obs_step (N,) the step of each observation, associations (N,) landmark ids (< 0:
    none)."""
    if not len(landmark_ids):
        return 0.0
    z_hat = expected_measurement(trajectory[:, None, :], landmarks[None], sensor.offset)
    chance = sensor.in_field_of_view(z_hat) & np.all(np.isfinite(trajectory), axis=1)[:, None]
    # each observation's column in the map (an id not in it: none)
    order = np.argsort(landmark_ids)
    at = np.minimum(np.searchsorted(landmark_ids, associations, sorter=order),
                    len(landmark_ids) - 1)
    col = order[at]
    mapped = landmark_ids[col] == associations
    seen = np.zeros_like(chance)
    seen[np.asarray(obs_step)[mapped], col[mapped]] = True
    chance |= seen
    D, total = int(seen.sum()), int(chance.sum())
    M = total - D
    if D == 0 or M == 0:
        return 0.0
    p = D / total
    return -(D * math.log(p) + M * math.log(1.0 - p))


class MultiHypothesisSmoother(Estimator):
    """GTSAM smoothers for the estimator's own and each alternative association setting, the
    one of lowest penalised objective reported (module docstring).

    Parameters: :class:`estimators.params.GtsamParams` with non-empty ``hypotheses``.
    """

    name = "gtsam"

    def __init__(self, params: GtsamParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        # The final marginals only for the hypothesis kept (add_final_covariances). The members
        # share the generator: a GTSAM smoother draws nothing from it.
        own = params.replace(hypotheses=[], final_covariances=False)
        self.labels = ["as given"] + [h.label() for h in params.hypotheses]
        settings = [own] + [own.replace(**h.overrides()) for h in params.hypotheses]
        self.members: list[GtsamSmoother | None] = [GtsamSmoother(p, rng) for p in settings]
        self.failures: dict[int, str] = {}     # hypothesis -> why it stopped

    def _each(self, call: Callable[[GtsamSmoother], Any]) -> list[Any]:
        """``call`` on every live member; an alternative that raises is dropped (recorded),
        hypothesis 0's exception is the estimator's."""
        out: list[Any] = []
        for h, m in enumerate(self.members):
            if m is None:
                out.append(None)
                continue
            if h == 0:
                out.append(call(m))
                continue
            try:       # any error of an alternative ends that hypothesis alone
                out.append(call(m))
            except Exception as e:
                self.members[h] = None
                self.failures[h] = f"{type(e).__name__}: {e}".splitlines()[0]
                out.append(None)
        return out

    def predict(self, control: np.ndarray) -> None:
        self._each(lambda m: m.predict(control))

    def correct(self, z: np.ndarray) -> StepAssociations:
        return self._each(lambda m: m.correct(z))[0]

    def correct_known(self, z: np.ndarray, truth_ids: np.ndarray) -> StepAssociations:
        del self.members[1:], self.labels[1:]   # given associations: one smoother is enough
        return self.members[0].correct_known(z, truth_ids)

    def estimate(self) -> Estimate:
        return self.members[0].estimate()

    def finish(self) -> FinalEstimate:
        finals = self._each(lambda m: m.finish())
        scores = [None if f is None else self._objective(m, f)
                  for m, f in zip(self.members, finals, strict=True)]
        ok = [h for h, s in enumerate(scores) if s is not None]
        best = min(ok, key=lambda h: scores[h]) if ok else 0
        final, member = finals[best], self.members[best]
        if self.params.final_covariances:
            final = member.add_final_covariances(final)
        info: dict[str, Any] = dict(final.info)
        info["hypothesis"] = best
        info["hypothesis_objectives"] = scores
        info["hypothesis_labels"] = list(self.labels)
        info["hypothesis_failures"] = {str(h): why for h, why in sorted(self.failures.items())}
        return FinalEstimate(final.trajectory, final.trajectory_cov, final.landmark_ids,
                             final.landmarks, final.landmark_covs, final.associations,
                             status=final.status, info=info)

    @staticmethod
    def _objective(member: GtsamSmoother, final: FinalEstimate) -> float | None:
        """J of one finished smoother; None when it failed or has no finite batch error."""
        error = final.info.get("batch_error_after")
        if (final.status != "ok" or error is None or not math.isfinite(error)
                or final.associations is None):
            return None
        usable = member.usable_observations()
        assoc = np.asarray(final.associations)
        dropped, landmarks = association_counts(assoc, usable)
        ids = np.unique(assoc[assoc >= 0])
        positions = member.batch_landmarks(ids)
        if positions is None:
            return None
        obs_step = np.repeat(np.arange(len(member.z_history)),
                             [len(z) for z in member.z_history])
        return (penalised_objective(float(error), dropped, landmarks,
                                    int(np.count_nonzero(usable)), member.params)
                + detection_charge(final.trajectory, positions, ids, obs_step, assoc,
                                   member.params.sensor))
