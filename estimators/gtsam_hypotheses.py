"""The multi-hypothesis smoother: several association settings side by side, the MAP kept.

A smoother's online association is one path through a search space with many local optima: on
a real log, settings that differ only in the association rule (nearest neighbour or JCBB, with
or without track confirmation) end at fixed points whose ATE differs by a factor of 5-16 (MRCLAM
dataset 6, data/configs/README.md), and no single setting is best on every log. What a
smoother can do, and a filter cannot, is compare the candidates afterwards under one model.
With ``GtsamParams.hypotheses`` the estimator runs one
:class:`estimators.gtsam_smoother.GtsamSmoother` for its own parameters (hypothesis 0) and one
per alternative setting (hypothesis h, its fields replacing the own ones), on the same steps;
each finishes as it would alone (revision, final re-association, batch solve; not the map
search), and ``finish`` reports the one of lowest penalised objective J
(``estimators/map_objective.py``): the batch error, a charge for each observation left without a
factor (as a false detection), ln N per landmark and the detection events' negative
log-likelihood. A hypothesis sets association fields only (:class:`AssociationHypothesis`):
every one shares the noise models, gates, prior and odometry, so the J of different hypotheses
are the same function of their associations. Without the landmark and detection charges
splitting a landmark into two always lowers J, and under clutter a map that keeps landmarks made
of false detections wins (an extra landmark absorbs false detections for less than dropping them
costs).

With ``map_search`` the kept hypothesis alone then searches its map
(:meth:`estimators.gtsam_smoother.GtsamSmoother.search_map`), at the cost of one search.

The online estimate (``correct``'s associations, ``estimate``; the metrics "ATE online", NIS,
new landmarks) is hypothesis 0's: which hypothesis wins is known only at the end. The final
trajectory, map and association sequence are the kept hypothesis', and so is
``info["revised_associations"]``, counted against that hypothesis' own online decisions. Each
hypothesis costs what a smoother costs. Oracle runs (``correct_known``) use hypothesis 0 alone:
the associations are given.

``info["hypothesis"]`` is the index kept (0 = the estimator's own settings, h = the h-th entry
of ``hypotheses``), ``info["hypothesis_objectives"]`` every J at its hypothesis' own fixed point,
before any map search (None for a failed one; the search's J is in ``info["map_search"]``),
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

from .base import Estimate, Estimator, FinalEstimate, StepAssociations
from .gtsam_smoother import GtsamSmoother
from .params import GtsamParams


class MultiHypothesisSmoother(Estimator):
    """GTSAM smoothers for the estimator's own and each alternative association setting, the
    one of lowest penalised objective reported (module docstring).

    Parameters: :class:`estimators.params.GtsamParams` with non-empty ``hypotheses``.
    """

    name = "gtsam"

    def __init__(self, params: GtsamParams, rng: np.random.Generator) -> None:
        super().__init__(params, rng)
        # The final marginals and the map search only for the hypothesis kept
        # (add_final_covariances, search_map): each costs what one smoother's does. The
        # members share the generator: a GTSAM smoother draws nothing from it.
        own = params.replace(hypotheses=[], final_covariances=False, map_search=False)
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
        if self.params.map_search and final.status == "ok":
            searched = member.search_map()
            if searched is not None:     # the searched graph's estimate, with its own status
                final = searched
            else:                        # no move kept: finish's estimate stands
                final = FinalEstimate(
                    final.trajectory, final.trajectory_cov, final.landmark_ids,
                    final.landmarks, final.landmark_covs, final.associations,
                    status=final.status,
                    info={**final.info, **member.map_search_entries(),
                          "failures": list(member.failures)})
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
        objective = member.objective()
        return None if objective is None else objective.total
