"""The benchmark's plain per-particle FastSLAM (fastslam/plain.py) is the same filter as the
vectorised one: with the same random draws it makes the same association decisions and reaches
the same particles, weights and maps."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import LEGO, require

from comparisons.harness import LogSpec, build_log
from comparisons.logs import read_log
from comparisons.logs.log import Log
from estimators import FastSLAMParams, make_estimator
from fastslam.plain import PlainFastSLAM

# The plain filter's 2x2 algebra (np.linalg.inv, (I - K H) Sigma) differs from the entry-wise
# arithmetic of the particle arrays in the last bits; over tens of steps that stays far below
# this.
RTOL = 1e-9


def follow(log: Log, steps: int, **overrides: object) -> int:
    """Run the plain and the vectorised filter side by side from one seed; compare after each
    step. Returns the number of landmark updates made."""
    params = FastSLAMParams.from_log(log, **overrides)
    plain = PlainFastSLAM(params, np.random.default_rng(5))
    vec = make_estimator("fastslam", params, np.random.default_rng(5))
    updates = 0
    for k in range(steps):
        z = log.observations(k)
        for f in (plain, vec):
            f.predict(log.controls[k])
            f.correct(z)
        mean, shown = plain.estimate()
        est = vec.estimate()
        at = f"step {k}"
        # the association decisions of every particle, before resampling
        np.testing.assert_array_equal(np.array(plain.choices, dtype=int).reshape(-1, len(z)).T,
                                      vec._choice_hist[-1], err_msg=at)
        first_new = plain.obs_seen - len(z)  # ids below it name landmarks of earlier steps
        updates += sum(0 <= lid < first_new for row in plain.choices for lid in row)
        kept = np.arange(len(plain.particles))
        np.testing.assert_array_equal(kept if plain.ancestors is None else plain.ancestors,
                                      vec._pending_parent, err_msg=at)
        poses = np.array([p.pose for p in plain.particles])
        np.testing.assert_allclose(poses, vec.ps.poses, rtol=RTOL, atol=RTOL, err_msg=at)
        np.testing.assert_allclose([p.log_weight for p in plain.particles], vec.ps.log_weights,
                                   rtol=RTOL, err_msg=at)
        for j, particle in enumerate(plain.particles):
            on = np.flatnonzero(vec.ps.active[j])
            ids = vec.ps.ids[j, on]
            assert sorted(lm.id for lm in particle.landmarks) == sorted(ids.tolist()), at
            by_id = {lm.id: lm for lm in particle.landmarks}
            for slot, lid in zip(on, ids, strict=True):
                scale = np.abs(vec.ps.covs[j, slot]).max()
                np.testing.assert_allclose(by_id[lid].mean, vec.ps.means[j, slot], rtol=RTOL,
                                           err_msg=at)
                np.testing.assert_allclose(by_id[lid].cov, vec.ps.covs[j, slot], rtol=0,
                                           atol=RTOL * scale, err_msg=at)
        np.testing.assert_allclose(mean, est.pose, rtol=RTOL, atol=RTOL, err_msg=at)
        assert sorted(lm.id for lm in shown) == sorted(est.landmark_ids.tolist()), at
    return updates


@pytest.mark.parametrize("assignment", ["sequential", "exclusive"])
def test_plain_follows_the_vectorised_filter_on_the_lego_log(assignment: str) -> None:
    require(LEGO)
    log = read_log(LEGO, format="lego").head(60)
    assert follow(log, 60, particles=10, assignment=assignment) > 100


def test_plain_follows_the_vectorised_filter_under_clutter() -> None:
    # contested observations: assign_exclusive per plain particle, the kernel's path for the
    # vectorised filter; existence counters prune the clutter's landmarks
    log = build_log(LogSpec(scenario="arena", scenario_seed=1,
                            scenario_changes={"scenario.steps": 25},
                            perturb={"clutter_rate": 5.0}), 1)
    assert follow(log, 25, particles=8, association="mahalanobis", resample_threshold=0.5) > 20
