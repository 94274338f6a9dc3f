"""Tests of the multi-hypothesis smoother (estimators/gtsam_hypotheses.py): the hypothesis it
keeps is exactly that smoother run alone, chosen by the penalised objective of every
hypothesis; failed hypotheses are never kept; oracle runs are one smoother; the parameters are
checked where they are written."""

from __future__ import annotations

import json
import math

import gtsam
import numpy as np
import pytest
from test_gtsam_smoother import drive, synthetic_log, synthetic_params

import estimators.gtsam_hypotheses as gh
import estimators.map_objective as mo
from comparisons.config import build_params, parse_config
from comparisons.errors import ConfigError
from comparisons.runner import run_estimator
from estimators import make_estimator
from estimators.gtsam_smoother import DEGENERATE_RANGE, GtsamSmoother
from estimators.models import RangeBearingSensor, expected_measurement
from estimators.params import AssociationHypothesis, GtsamParams

HYPOTHESES = [{"association": "likelihood"}, {"track_confirmation": (2, 3)}]


@pytest.fixture(scope="module")
def log():
    return synthetic_log(clutter_every=3)


def base(log, **overrides) -> GtsamParams:
    return synthetic_params(log, **{"association": "mahalanobis", "reassociate": True,
                                    "robust_kernel": 1.345, **overrides})


def objective_of(trace, params: GtsamParams, log, positions: dict[int, np.ndarray]) -> float:
    """J of the module docstring, from a run's final estimate, the log and the landmarks' batch
    positions (not the estimator's code)."""
    final = trace.final
    usable = log.obs_z[:, 0] > DEGENERATE_RANGE * params.sensor.sigma_range
    assoc = final.associations
    dropped = int(np.count_nonzero(usable & (assoc < 0)))
    landmarks = len(np.unique(assoc[assoc >= 0]))
    # the dropped ones as false detections, Poisson over the steps, uniform over the range
    # extent x field of view, priced against an associated observation's Gaussian normaliser
    sensor = params.sensor
    volume = (min(sensor.max_range, log.obs_z[usable, 0].max())
              * (sensor.fov_max - sensor.fov_min))
    clutter = 0.0 if not dropped else dropped * (
        1 + math.log(log.num_steps * volume / dropped)
        - math.log(2 * math.pi * sensor.sigma_range * sensor.sigma_bearing))
    # detections and misses of every landmark holding an observation, step by step, at its
    # position in the batch solution (positions: id -> (2,))
    hits = misses = 0
    for j in np.unique(assoc[assoc >= 0]):
        for step in range(log.num_steps):
            observed = bool(np.any(assoc[log.obs_step == step] == j))
            z = expected_measurement(final.trajectory[step], positions[int(j)],
                                     params.sensor.offset)
            if observed:
                hits += 1
            elif params.sensor.in_field_of_view(z):
                misses += 1
    p = hits / (hits + misses)
    detection = -(hits * math.log(p) + misses * math.log(1 - p)) if 0 < p < 1 else 0.0
    return (final.info["batch_error_after"] + clutter
            + math.log(int(np.count_nonzero(usable))) * landmarks + detection)


def batch_positions(log, params: GtsamParams) -> dict[int, np.ndarray]:
    """Every landmark's position in the batch solution of a smoother run alone on ``log``,
    read from GTSAM's values (tentative and pruned landmarks included)."""
    est = GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log)
    est.finish()
    values = est._batch_result
    keys = values.keys()           # a gtsam KeyVector, not a dict
    return {int(gtsam.Symbol(key).index()): values.atPoint2(key) for key in keys
            if gtsam.Symbol(key).chr() == ord("l")}


@pytest.fixture(scope="module")
def runs(log):
    """The multi-hypothesis run, each hypothesis run alone, and their landmarks' positions."""
    params = base(log, hypotheses=HYPOTHESES)
    multi = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    settings = [base(log, **AssociationHypothesis(**h).overrides()) for h in [{}, *HYPOTHESES]]
    alone = [run_estimator(log, "gtsam", p, np.random.default_rng(0)) for p in settings]
    positions = [batch_positions(log, p) for p in settings]
    return params, multi, alone, positions


def test_built_through_the_registry(log):
    assert isinstance(make_estimator("gtsam", base(log, hypotheses=HYPOTHESES),
                                     np.random.default_rng(0)), gh.MultiHypothesisSmoother)
    assert isinstance(make_estimator("gtsam", base(log), np.random.default_rng(0)), GtsamSmoother)


def test_objectives_are_each_hypothesis_run_alone(log, runs):
    params, multi, alone, positions = runs
    want = [objective_of(t, params, log, lm) for t, lm in zip(alone, positions, strict=True)]
    np.testing.assert_allclose(multi.final.info["hypothesis_objectives"], want, rtol=1e-9)
    assert multi.final.info["hypothesis"] == int(np.argmin(want))


def test_objectives_count_tentative_landmarks_too(log):
    """Without the final re-association tentative landmarks keep their observations: they are
    charged like the reported ones (ln N each, and their misses)."""
    params = base(log, reassociate=False, hypotheses=HYPOTHESES)
    multi = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    settings = [params.replace(hypotheses=[], **AssociationHypothesis(**h).overrides())
                for h in [{}, *HYPOTHESES]]
    alone = [run_estimator(log, "gtsam", p, np.random.default_rng(0)) for p in settings]
    confirmed = alone[2].final
    held = np.unique(confirmed.associations[confirmed.associations >= 0])
    assert len(held) > len(confirmed.landmark_ids), "the case needs tentative landmarks"
    want = [objective_of(t, params, log, batch_positions(log, p))
            for t, p in zip(alone, settings, strict=True)]
    np.testing.assert_allclose(multi.final.info["hypothesis_objectives"], want, rtol=1e-9)


def test_kept_hypothesis_is_that_smoother_alone(log, runs):
    _, multi, alone, _ = runs
    h = multi.final.info["hypothesis"]
    # The case must discriminate: the confirmation keeps the clutter out of the map, and that
    # landmark's charge decides (the errors alone are nearly equal).
    assert h == 2
    kept, other = alone[h].final, alone[0].final
    assert len(kept.landmark_ids) < len(other.landmark_ids)
    f = multi.final
    np.testing.assert_allclose(f.trajectory, kept.trajectory, atol=1e-9)
    np.testing.assert_allclose(f.trajectory_cov, kept.trajectory_cov, atol=1e-9)
    np.testing.assert_array_equal(f.associations, kept.associations)
    np.testing.assert_array_equal(f.landmark_ids, kept.landmark_ids)
    np.testing.assert_allclose(f.landmarks, kept.landmarks, atol=1e-9)
    np.testing.assert_allclose(f.landmark_covs, kept.landmark_covs, atol=1e-9)


def test_online_estimate_is_hypothesis_zero(runs):
    _, multi, alone, _ = runs
    np.testing.assert_array_equal(multi.associations, alone[0].associations)
    np.testing.assert_allclose(multi.poses, alone[0].poses, atol=1e-9)


def test_a_failed_hypothesis_is_never_kept(log, monkeypatch):
    params = base(log, hypotheses=HYPOTHESES)
    finish = GtsamSmoother.finish

    def failing(self):
        final = finish(self)
        if self.params.track_confirmation is not None:      # the one that would win
            final.status = "batch solve failed (test)"
        return final

    monkeypatch.setattr(GtsamSmoother, "finish", failing)
    trace = run_estimator(log, "gtsam", params, np.random.default_rng(0))
    objectives = trace.final.info["hypothesis_objectives"]
    assert objectives[2] is None
    assert trace.final.info["hypothesis"] == int(np.argmin(objectives[:2]))
    assert trace.final.status == "ok"


def test_when_every_hypothesis_fails_hypothesis_zero_is_reported(log, monkeypatch):
    finish = GtsamSmoother.finish

    def failing(self):
        final = finish(self)
        final.status = "batch solve failed (test)"
        return final

    monkeypatch.setattr(GtsamSmoother, "finish", failing)
    trace = run_estimator(log, "gtsam", base(log, hypotheses=HYPOTHESES), np.random.default_rng(0))
    assert trace.final.info["hypothesis"] == 0
    assert trace.final.info["hypothesis_objectives"] == [None, None, None]
    assert trace.final.status == "batch solve failed (test)"


def test_an_alternative_that_raises_ends_alone(log, runs, monkeypatch):
    _, multi, _, _ = runs
    correct = GtsamSmoother.correct

    def raising(self, z):
        if self.params.track_confirmation is not None and len(self.z_history) == 40:
            raise FloatingPointError("boom")
        return correct(self, z)

    monkeypatch.setattr(GtsamSmoother, "correct", raising)
    trace = run_estimator(log, "gtsam", base(log, hypotheses=HYPOTHESES), np.random.default_rng(0))
    info = trace.final.info
    assert trace.final.status == "ok"
    assert info["hypothesis_failures"] == {"2": "FloatingPointError: boom"}
    assert info["hypothesis_objectives"][2] is None
    np.testing.assert_allclose(info["hypothesis_objectives"][:2],
                               multi.final.info["hypothesis_objectives"][:2], rtol=1e-12)


def test_oracle_run_is_one_smoother(log):
    multi = run_estimator(log, "gtsam", base(log, hypotheses=HYPOTHESES),
                          np.random.default_rng(0), oracle=True)
    plain = run_estimator(log, "gtsam", base(log), np.random.default_rng(0), oracle=True)
    assert multi.final.info["hypothesis"] == 0
    assert len(multi.final.info["hypothesis_objectives"]) == 1
    assert multi.final.info["hypothesis_labels"] == ["as given"]
    np.testing.assert_allclose(multi.final.trajectory, plain.final.trajectory, atol=1e-9)
    np.testing.assert_array_equal(multi.final.associations, plain.final.associations)


def test_detection_charge_counts_chances_and_misses():
    """Two landmarks in view at 4 steps: 3 + 1 detections, so p = 1/2 and the charge is
    -(4 ln 1/2 + 4 ln 1/2); a landmark out of view and never observed is no chance."""
    sensor = RangeBearingSensor(0.0, 1.0, 0.1, -1.0, 1.0, 10.0)
    trajectory = np.zeros((4, 3))
    landmarks = np.array([[5.0, 0.0], [5.0, 1.0], [-5.0, 0.0]])   # the last one behind
    obs_step = np.array([0, 0, 1, 2, 3])
    assoc = np.array([0, 1, 0, 0, -1])
    got = mo.detection_charge(trajectory, landmarks, np.array([0, 1, 2]), obs_step, assoc, sensor)
    assert math.isclose(got, -8 * math.log(0.5))
    # every chance taken: nothing to pay; a landmark observed from behind is a chance taken
    full = mo.detection_charge(trajectory[:1], landmarks, np.array([0, 1, 2]),
                               np.array([0, 0, 0]), np.array([0, 1, 2]), sensor)
    assert full == 0.0


def test_a_duplicate_pays_for_its_misses():
    """The same detections split between a landmark and its copy cost more than on one."""
    sensor = RangeBearingSensor(0.0, 1.0, 0.1, -1.0, 1.0, 10.0)
    trajectory = np.zeros((10, 3))
    obs_step = np.arange(10)
    one = mo.detection_charge(trajectory, np.array([[5.0, 0.0], [5.0, 2.0]]), np.array([0, 1]),
                              np.concatenate([obs_step, obs_step[:5]]),
                              np.concatenate([np.zeros(10, int), np.ones(5, int)]), sensor)
    split = mo.detection_charge(trajectory, np.array([[5.0, 0.0], [5.0, 2.0], [5.0, 0.1]]),
                                np.array([0, 1, 2]), np.concatenate([obs_step, obs_step[:5]]),
                                np.concatenate([np.where(obs_step < 5, 0, 2), np.ones(5, int)]),
                                sensor)
    assert split > one


def test_hypothesis_fields():
    h = AssociationHypothesis(association="jcbb", track_confirmation="none")
    assert h.overrides() == {"association": "jcbb", "track_confirmation": None}
    assert AssociationHypothesis().overrides() == {}
    with pytest.raises(ValueError):
        AssociationHypothesis(gate_probability=0.5)    # it would change the objective's charge


@pytest.mark.parametrize(("table", "where"), [
    ({"hypotheses": [{"association": "mahalanobis"}, {"track_confirmation": [3, 2]}]},
     "estimators.gtsam.hypotheses[1]"),
    ({"hypotheses": [{"association": "nearest"}]}, "estimators.gtsam.hypotheses[0].association"),
])
def test_bad_hypotheses_name_their_entry(log, table, where):
    with pytest.raises(ConfigError) as err:
        build_params(log, parse_config({"estimators": {"gtsam": table}}), "gtsam")
    assert where in str(err.value)


def test_hypotheses_are_judged_against_the_setting_inherited_from_params(log):
    # [params] sets the confirmation the smoother inherits: switching it off is an alternative,
    # repeating it is not, and both are said when the configuration is read.
    inherited = {"params": {"track_confirmation": [2, 5]}}
    cfg = parse_config({**inherited, "estimators": {"gtsam": {
        "hypotheses": [{"track_confirmation": "none"}]}}})
    params = build_params(log, cfg, "gtsam")
    assert params.track_confirmation == (2, 5)
    assert [h.track_confirmation for h in params.hypotheses] == ["none"]
    with pytest.raises(ConfigError) as err:
        parse_config({**inherited, "estimators": {"gtsam": {
            "hypotheses": [{"track_confirmation": [2, 5]}]}}})
    assert "estimators.gtsam.hypotheses[0]" in str(err.value)
    assert "smoother's own" in str(err.value)


def test_hypotheses_round_trip_through_the_written_configuration(log):
    entries = [{"association": "mahalanobis", "track_confirmation": "none"},
               {"track_confirmation": [2, 3]}]
    params = build_params(log, parse_config({"estimators": {"gtsam": {"hypotheses": entries}}}),
                          "gtsam")
    written = params.to_dict()["hypotheses"]
    assert written == entries and json.loads(json.dumps(written)) == entries
    again = build_params(log, parse_config({"estimators": {"gtsam": {"hypotheses": written}}}),
                         "gtsam")
    assert again.hypotheses == params.hypotheses


@pytest.mark.parametrize("entries", [
    [{}],                                                   # the own setting again
    [{"association": "mahalanobis"}],                       # what base() already is
    [{"association": "likelihood"}, {"association": "likelihood", "track_confirmation": "none"}],
])
def test_a_hypothesis_that_repeats_a_setting_is_refused(log, entries):
    with pytest.raises(ValueError, match="the same association setting"):
        base(log, hypotheses=entries)


def test_a_single_smoother_refuses_hypotheses(log):
    with pytest.raises(ValueError, match="build"):
        GtsamSmoother(base(log, hypotheses=HYPOTHESES), np.random.default_rng(0))
