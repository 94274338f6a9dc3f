"""The GTSAM smoother with self-calibration (estimators/gtsam_smoother.py, "Self-calibration"):
its association covariances against GTSAM's batch marginals, an injected calibration recovered
online on a short simulated log, the report, the revision on the calibrated model, and the
smoother without ``calibrate`` left as it was (GTSAM's own factors only)."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import C, L, X

import estimators.gtsam_smoother as gs
from comparisons.harness import score
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario, simulate_seeded
from estimators import params_class
from estimators.gtsam_calibration import CALIBRATION_KEY, observation_factor, odometry_factor
from estimators.models import mahalanobis_squared, measurement_residual

NAMES = ["travel_scale", "range_scale", "range_offset", "bearing_offset"]


def calibration_log(steps: int, seed: int = 1):
    """arena_calibration (travel x1.05, range x1.03 + 40 mm, bearing +2 deg), shortened."""
    scenario = dataclasses.replace(load_scenario("arena_calibration"), steps=steps)
    return simulate_seeded(scenario, seed)


def drive(est: gs.GtsamSmoother, log, steps: int) -> None:
    for k in range(steps):
        est.predict(log.controls[k])
        est.correct(log.observations(k))


def test_calibrated_innovations_match_gtsam_marginals():
    """S, JCBB's P and the residuals of the calibrated association equal those of GTSAM's batch
    marginals after adding the calibrated odometry factor (H: the calibrated factor's own
    Jacobian); the pre-gate stays a lower bound of every exact distance."""
    log = calibration_log(40, seed=2)
    params = params_class("gtsam").from_log(log, calibrate=NAMES, relinearize_threshold=0.0,
                                            relinearize_skip=1)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, 30)
    for _ in range(5):      # converge, so that the estimate is iSAM2's linearisation point
        est.isam.update()
    est._cache(full=True)
    k = 30
    est.predict(log.controls[k])
    dS, odo_cov = est._take_pending()
    step = est._calibrated_step()
    cand = np.flatnonzero(~est.pruned)
    z = log.observations(k)
    assert len(cand) >= 3 and len(z)
    dz, S, Sigma = est._innovations(z, None, dS, odo_cov, cand, joint=True, step=step)

    cal, p = est.calib, est.calib.dim
    graph = gtsam.NonlinearFactorGraph()
    graph.push_back(est.graph)
    graph.add(odometry_factor(X(est.k), X(est.k + 1), C(0), cal, step.controls, est.floor,
                              offset=est.offset))
    values = est.isam.calculateEstimate()
    values.insert(X(est.k + 1), step.S_pred)
    marginals = gtsam.Marginals(graph, values)
    keys = [X(est.k + 1), C(0), *[L(int(j)) for j in cand]]
    T = np.eye(3 + p + 2 * len(cand))
    T[:3, :3] = gs.sensor_tangent_to_robot_world(step.S_pred.theta(), est.offset)
    joint = marginals.jointMarginalCovariance(keys).fullMatrix()
    np.testing.assert_allclose(Sigma, T @ joint @ T.T, rtol=1e-5, atol=1e-9)

    sr, sb = log.sensor.sigma_range, log.sensor.sigma_bearing
    c = values.atVector(CALIBRATION_KEY)
    x = gs.robot_pose(step.S_pred, est.offset)
    for i, j in enumerate(cand):
        f = observation_factor(X(est.k + 1), L(int(j)), C(0), cal, z[0], offset=est.offset)
        H = np.diag([sr, sb]) @ f.linearize(values).jacobian()[0]   # keys (X, L, C)
        P = marginals.jointMarginalCovariance([X(est.k + 1), L(int(j)), C(0)]).fullMatrix()
        np.testing.assert_allclose(S[i], H @ P @ H.T + np.diag([sr**2, sb**2]), rtol=1e-5)
        z_hat = cal.measure(x, values.atPoint2(L(int(j))), c)
        np.testing.assert_allclose(dz[0, i], measurement_residual(z[0], z_hat), atol=1e-9)
    bound = est._pregate_distances(z, None, dS, odo_cov, cand, step)
    assert np.all(bound <= mahalanobis_squared(dz, S) * (1 + 1e-9))


def test_first_landmark_marginals_include_the_calibration():
    """A new landmark's cached marginal (from its one observation, h_c^-1 on the joint of the
    pose and c) is GTSAM's marginal at the same linearisation point; leaving out c's
    uncertainty would not be (here the range offset's prior alone is a range sigma)."""
    log = calibration_log(15)
    params = params_class("gtsam").from_log(log, calibrate=NAMES, relinearize_threshold=0.0,
                                            relinearize_skip=1)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    checked = 0
    for k in range(log.num_steps):
        est.predict(log.controls[k])
        out = est.correct(log.observations(k))
        new = np.unique(out.landmark_ids[out.is_new])
        if not len(new):
            continue
        for _ in range(3):   # converge: a new landmark's factor then has no residual left
            est.isam.update()
        values = est.isam.calculateEstimate()
        marginals = gtsam.Marginals(est.graph, values)
        xc = marginals.jointMarginalCovariance([X(est.k), C(0)]).fullMatrix()
        S = values.atPose2(X(est.k))
        ours = est._first_marginals(new, S, xc[:3, :3], values.atVector(C(0)), xc)
        gtsam_own = np.array([marginals.marginalCovariance(L(int(j))) for j in new])
        np.testing.assert_allclose(ours, gtsam_own, rtol=1e-3, atol=1e-9 * np.abs(ours).max())
        pose_only = xc.copy()
        pose_only[3:, :] = pose_only[:, 3:] = 0.0
        without_c = est._first_marginals(new, S, xc[:3, :3], values.atVector(C(0)), pose_only)
        assert np.abs(without_c - gtsam_own).max() > 0.05 * np.abs(gtsam_own).max()
        checked += len(new)
    assert checked >= 3


def test_online_smoother_recovers_injected_calibration():
    """150 steps of arena_calibration with the smoother's own association: every parameter
    within 3 sigma of the injected truth with a finite positive sigma well below its prior's,
    reported in EKF-SLAM's shape; the map and path that the uncalibrated smoother loses."""
    log = calibration_log(150)
    rng = np.random.default_rng(0)
    params = params_class("gtsam").from_log(log, calibrate=NAMES)
    trace = run_estimator(log, "gtsam", params, rng)
    assert trace.final.status == "ok" and not trace.final.info["failures"]
    report = trace.final.info["calibration"]
    truth = log.info["calibration_truth"]
    ekf = params_class("ekf").from_log(log, calibrate=NAMES)
    ekf_report = run_estimator(log, "ekf", ekf, rng).final.info["calibration"]
    assert list(report) == list(ekf_report)
    prior = dict(zip(NAMES, [0.1, 0.1, log.sensor.sigma_range, log.sensor.sigma_bearing],
                     strict=True))
    for name in NAMES:
        r = report[name]
        assert set(r) == set(ekf_report[name]) == {"estimate", "sigma", "nominal"}
        assert math.isfinite(r["sigma"]) and 0.0 < r["sigma"] < 0.2 * prior[name], (name, r)
        assert abs(r["estimate"] - truth[name]) <= 3 * r["sigma"], (name, r, truth[name])
    m = score(log, trace)
    plain = score(log, run_estimator(log, "gtsam", params_class("gtsam").from_log(log), rng))
    assert (m["landmarks"], m["spurious"]) == (6, 0)
    assert m["association_accuracy"] > 0.95 > plain["association_accuracy"]
    assert m["ate_rmse"] < 0.2 * plain["ate_rmse"]


def test_calibration_report_without_final_covariances():
    """The report's sigmas come from the batch's marginal of C(0) also when the final
    trajectory marginals are off (a marginal of its own)."""
    log = calibration_log(40)
    reports = []
    for final in (True, False):
        params = params_class("gtsam").from_log(log, calibrate=NAMES, final_covariances=final)
        est = gs.GtsamSmoother(params, np.random.default_rng(0))
        drive(est, log, log.num_steps)
        out = est.finish()
        assert (out.trajectory_cov is None) is not final
        reports.append(out.info["calibration"])
    for name in NAMES:
        assert reports[1][name] == pytest.approx(reports[0][name], rel=1e-9)


def test_revision_scores_on_the_calibrated_model():
    """With an outlier gate, a revision that scored on the nominal model would drop the
    observations the injected errors push out of it (about a quarter here); on the calibrated
    model it keeps them, and the rebuilt graph keeps C(0) and the calibrated factors."""
    log = calibration_log(100)
    params = params_class("gtsam").from_log(log, calibrate=NAMES, revise=True, revise_every=25,
                                            outlier_probability=0.999)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(est, log, log.num_steps)
    out = est.finish()
    assert out.status == "ok" and out.info["revisions"] >= 4
    assert out.info["revised_associations"] <= 0.02 * len(log.obs_z)
    observations = [est.graph.at(i) for i in range(est.graph.size())
                    if gs._is_observation(est.graph.at(i))]
    assert observations and all(list(f.keys())[-1] == CALIBRATION_KEY for f in observations)
    assert set(out.info["calibration"]) == set(NAMES)


def test_predictions_without_a_correction_chain_the_calibrated_motion():
    """Two predictions, then a correction without observations: one calibrated odometry factor
    over both controls, and the pose is the calibrated motion twice (here at the prior mean)."""
    log = calibration_log(5)
    params = params_class("gtsam").from_log(log, calibrate=NAMES)
    est = gs.GtsamSmoother(params, np.random.default_rng(0))
    factors = est.graph.size()
    est.predict(log.controls[0])
    est.predict(log.controls[1])
    est.correct(np.zeros((0, 2)))
    assert est.graph.size() == factors + 1
    cal = est.calib
    x = cal.move(cal.move(params.start_pose, log.controls[0], cal.prior_mean), log.controls[1],
                 cal.prior_mean)
    np.testing.assert_allclose(est.estimate().pose, x, atol=1e-6)


def test_without_calibrate_the_smoother_is_unchanged():
    """No calibrate: no C(0), GTSAM's own factors only, no report. A calibration held at
    nominal by a tiny prior gives the same associations and, to round-off, the same
    estimate: the calibrated graph reduces to the nominal one."""
    log = simulate_seeded("arena", 1)
    steps = 60
    plain = gs.GtsamSmoother(params_class("gtsam").from_log(log), np.random.default_rng(0))
    drive(plain, log, steps)
    assert plain.calib is None and plain.c is None
    kinds = {type(plain.graph.at(i)) for i in range(plain.graph.size())}
    assert kinds == {gtsam.PriorFactorPose2, gtsam.BetweenFactorPose2, gtsam.BearingRangeFactor2D}
    assert not plain.isam.calculateEstimate().exists(CALIBRATION_KEY)
    out = plain.finish()
    assert "calibration" not in out.info

    params = params_class("gtsam").from_log(log, calibrate=["range_offset"],
                                            calibration_sigmas={"range_offset": 1e-6})
    pinned = gs.GtsamSmoother(params, np.random.default_rng(0))
    drive(pinned, log, steps)
    held = pinned.finish()
    np.testing.assert_array_equal(held.associations, out.associations)
    # the two batch solves stop at Levenberg-Marquardt's tolerance from slightly different
    # iSAM2 estimates: equal to a thousandth of a range sigma
    tol = 1e-3 * log.sensor.sigma_range
    np.testing.assert_allclose(held.trajectory[:, :2], out.trajectory[:, :2], atol=tol, rtol=0)
    np.testing.assert_allclose(held.trajectory[:, 2], out.trajectory[:, 2],
                               atol=1e-3 * log.sensor.sigma_bearing, rtol=0)
    np.testing.assert_allclose(held.landmarks, out.landmarks, atol=tol, rtol=0)
    assert abs(held.info["calibration"]["range_offset"]["estimate"]) < 1e-5
