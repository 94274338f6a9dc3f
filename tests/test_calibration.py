"""Self-calibration: the calibrated models and their Jacobians, the observability rule, the
configuration keys, the simulator's injected errors, EKF-SLAM's augmented state and the GTSAM
calibration factors and batch smoother."""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from finite_differences import numeric_jacobian
from gtsam.symbol_shorthand import C, L, X
from gtsam.utils.numerical_derivative import (
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
)
from pydantic import ValidationError

from comparisons.config import build_params, parse_config
from comparisons.errors import ConfigError
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario, simulate_seeded
from comparisons.simulator.scenario import parse_scenario
from estimators import params_class
from estimators.calibration import (
    ANCHOR_SIGMA_MAX,
    Calibration,
    CalibrationError,
    check_observability,
    nominal,
)
from estimators.ekf_slam import EKFSLAM
from estimators.gtsam_calibration import (
    observation_error,
    observation_factor,
    odometry_covariance,
    odometry_error,
    odometry_factor,
    predict_chain,
    smooth_with_calibration,
)
from estimators.models import DifferentialDrive, OdometryIncrement, RangeBearingSensor

SENSOR = RangeBearingSensor(offset=30.0, sigma_range=20.0, sigma_bearing=0.02)
DD = DifferentialDrive(wheel_gauge=155.0, motion_factor=0.05, turn_factor=0.1)
ODO = OdometryIncrement()
DD_ALL = ["travel_scale", "left_scale", "wheel_gauge", "range_scale", "range_offset",
          "bearing_offset"]
ODO_ALL = ["translation_scale", "yaw_rate_scale", "range_scale", "range_offset",
           "bearing_offset"]


def anchored(names: list[str]) -> dict[str, float]:
    return {"range_scale": ANCHOR_SIGMA_MAX} if "range_scale" in names else {}


def calibration(motion, names: list[str]) -> tuple[Calibration, np.ndarray]:
    """A calibration over ``names`` and a c away from nominal (so no term vanishes)."""
    cal = Calibration.build(names, motion, SENSOR, anchored(names))
    c = cal.prior_mean + np.array([{"range_offset": 35.0, "bearing_offset": 0.04}.get(n, 0.0)
                                   for n in cal.names])
    c = c * np.array([1.0 if n in ("range_offset", "bearing_offset") else 1.0 + 0.03 * (i + 1)
                      for i, n in enumerate(cal.names)])
    return cal, c


CASES = [(DD, DD_ALL, np.array([40.0, 55.0])), (DD, ["right_scale", "range_scale"],
                                                np.array([-20.0, 35.0])),
         (ODO, ODO_ALL, np.array([0.3, 0.05, 0.2]))]
# Chains of controls (predictions without a correction between them: one odometry factor).
CHAIN_CASES = [(DD, DD_ALL, np.array([[40.0, 55.0], [-20.0, 35.0]])),
               (ODO, ODO_ALL, np.array([[0.3, 0.05, 0.2], [0.1, -0.02, -0.4], [0.2, 0.0, 0.1]]))]


# --- the calibrated models ----------------------------------------------------------------
@pytest.mark.parametrize("motion, names, u", CASES)
def test_calibrated_control_jacobians(motion, names, u):
    cal, c = calibration(motion, names)
    _, A, B = cal.control(u, c)
    assert np.allclose(A, numeric_jacobian(lambda v: cal.control(v, c)[0], u), atol=1e-7)
    assert np.allclose(B, numeric_jacobian(lambda v: cal.control(u, v)[0], c), atol=1e-6)


@pytest.mark.parametrize("motion, names, u", CASES)
def test_calibrated_motion_jacobians(motion, names, u):
    cal, c = calibration(motion, names)
    pose = np.array([120.0, -40.0, 2.8])
    G, V, Cc = cal.motion_jacobians(pose, u, c)
    assert np.allclose(G, numeric_jacobian(lambda x: cal.move(x, u, c), pose, wrap_rows=(2,)),
                       atol=1e-6)
    assert np.allclose(V, numeric_jacobian(lambda v: cal.move(pose, v, c), u, wrap_rows=(2,)),
                       atol=1e-6)
    assert np.allclose(Cc, numeric_jacobian(lambda v: cal.move(pose, u, v), c, wrap_rows=(2,)),
                       atol=1e-5)


def test_calibrated_motion_is_the_model_on_a_scaled_control():
    cal, c = calibration(DD, ["travel_scale", "wheel_gauge"])
    u, pose = np.array([30.0, 50.0]), np.array([1.0, 2.0, 0.3])
    k, g = c
    # the same robot with wheels k times the nominal travel and a gauge g times the nominal one
    real = DifferentialDrive(wheel_gauge=155.0 * g).move(pose, k * u)
    assert np.allclose(cal.move(pose, u, c), real)
    assert np.allclose(cal.move(pose, u, cal.prior_mean), DD.move(pose, u))


@pytest.mark.parametrize("motion, names", [(DD, DD_ALL), (ODO, ODO_ALL),
                                           (DD, ["range_offset"])])
def test_calibrated_measurement_jacobians(motion, names):
    cal, c = calibration(motion, names)
    pose = np.array([100.0, 200.0, -2.9])
    lms = np.array([[900.0, 700.0], [-300.0, 250.0], [150.0, -800.0]])
    Hx, Hm, Hc = cal.measurement_jacobians(pose, lms, c)
    for j, m in enumerate(lms):
        assert np.allclose(Hx[j], numeric_jacobian(lambda x, m=m: cal.measure(x, m, c), pose,
                                                   wrap_rows=(1,)), atol=1e-6)
        assert np.allclose(Hm[j], numeric_jacobian(lambda v: cal.measure(pose, v, c), m,
                                                   wrap_rows=(1,)), atol=1e-6)
        assert np.allclose(Hc[j], numeric_jacobian(lambda v, m=m: cal.measure(pose, m, v), c,
                                                   wrap_rows=(1,)), atol=1e-5)


def test_calibrated_measurement_is_scaled_and_offset():
    cal, c = calibration(DD, ["range_scale", "range_offset", "bearing_offset"])
    pose, m = np.array([0.0, 0.0, 0.0]), np.array([1030.0, 0.0])
    s, o, ob = c
    assert np.allclose(cal.measure(pose, m, c), [s * 1000.0 + o, ob])


@pytest.mark.parametrize("motion, names", [(DD, DD_ALL), (ODO, ODO_ALL)])
def test_calibrated_inverse_and_its_jacobians(motion, names):
    cal, c = calibration(motion, names)
    pose, m = np.array([100.0, 200.0, 2.0]), np.array([-500.0, 900.0])
    z = cal.measure(pose, m, c)
    m2, Jx, Jz, Jc = cal.inverse(pose, z, c)
    assert np.allclose(m2, m)
    assert np.allclose(Jx, numeric_jacobian(lambda x: cal.inverse(x, z, c)[0], pose), atol=1e-6)
    assert np.allclose(Jz, numeric_jacobian(lambda v: cal.inverse(pose, v, c)[0], z), atol=1e-6)
    assert np.allclose(Jc, numeric_jacobian(lambda v: cal.inverse(pose, z, v)[0], c), atol=1e-5)
    # removing the calibration from an observation gives the nominal model's measurement
    assert np.allclose(cal.true_observations(z, c), cal.measure(pose, m, cal.prior_mean))


# --- observability ----------------------------------------------------------------------
@pytest.mark.parametrize("motion, names, word", [
    (DD, ["travel_scale", "wheel_gauge", "range_scale"], "not observable"),
    (DD, ["left_scale", "right_scale", "wheel_gauge", "range_scale"], "not observable"),
    (ODO, ["translation_scale", "range_scale"], "not observable"),
    (DD, ["travel_scale", "left_scale", "right_scale"], "redundant"),
    (DD, ["yaw_rate_scale"], "not a parameter of the differential_drive"),
    (ODO, ["wheel_gauge"], "not a parameter of the odometry_increment"),
    (DD, ["range_scale", "range_scale"], "twice"),
    (DD, ["scale"], "unknown calibration parameter"),
])
def test_unobservable_or_bad_sets_are_refused(motion, names, word):
    with pytest.raises(CalibrationError, match=word) as err:
        check_observability(names, motion)
    assert err.value.key == "calibrate"


@pytest.mark.parametrize("motion, names", [
    (DD, ["travel_scale", "range_scale", "range_offset", "bearing_offset"]),
    (DD, ["travel_scale", "wheel_gauge", "range_offset"]),
    (DD, ["left_scale", "wheel_gauge", "range_scale"]),
    (ODO, ["translation_scale", "yaw_rate_scale", "range_offset", "bearing_offset"]),
    (ODO, ["yaw_rate_scale", "range_scale"]),
])
def test_observable_sets_say_why(motion, names):
    why = check_observability(names, motion)
    assert list(why) == names and all(why.values())


def test_an_anchoring_prior_makes_the_scale_well_posed():
    names = ["translation_scale", "range_scale"]
    with pytest.raises(CalibrationError, match="anchor"):
        check_observability(names, ODO, {"range_scale": 2 * ANCHOR_SIGMA_MAX})
    why = check_observability(names, ODO, {"range_scale": ANCHOR_SIGMA_MAX})
    assert "anchoring prior" in why["range_scale"]


def test_scale_null_direction_is_exact_without_sensor_offset():
    """The rule's reason: scaling the world by lambda and (t, s_r) by (lambda, 1 / lambda)
    changes no predicted measurement (sensor offset 0)."""
    sensor = dataclasses.replace(SENSOR, offset=0.0)
    cal = Calibration.build(["translation_scale", "range_scale"], ODO, sensor,
                            {"range_scale": 0.01})
    lam, c = 1.2, np.array([1.0, 1.0])
    pose, u, m = np.array([1.0, 2.0, 0.4]), np.array([0.3, 0.1, 0.2]), np.array([3.0, -1.0])
    moved = cal.move(pose, u, c)
    scaled = cal.move(np.r_[lam * pose[:2], pose[2]], u, np.array([lam, 1 / lam]))
    assert np.allclose(scaled, np.r_[lam * moved[:2], moved[2]])
    assert np.allclose(cal.measure(np.r_[lam * pose[:2], pose[2]], lam * m, [lam, 1 / lam]),
                       cal.measure(pose, m, c))


# --- configuration --------------------------------------------------------------------
def test_calibrate_in_a_run_config_names_the_key():
    log = simulate_seeded("arena", 1)
    cfg = parse_config({"params": {"calibrate": ["translation_scale"]}}, "c.toml")
    with pytest.raises(ConfigError, match=r"c\.toml: estimators\.ekf\.calibrate: .*"
                                          "differential_drive") as err:
        build_params(log, cfg, "ekf")
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=r"params\.calibrate: unknown calibration parameter"):
        parse_config({"params": {"calibrate": ["gauge"]}}, "c.toml")
    with pytest.raises(ConfigError, match=r"params\.calibration_sigmas: 'range_scale' is not"):
        parse_config({"params": {"calibrate": ["range_offset"],
                                 "calibration_sigmas": {"range_scale": 0.01}}}, "c.toml")
    cfg = parse_config({"params": {"calibrate": ["travel_scale", "range_scale"],
                                   "calibration_sigmas": {"range_scale": 0.02}}}, "c.toml")
    p = build_params(log, cfg, "ekf")
    assert p.calibrate == ["travel_scale", "range_scale"]
    assert p.to_dict()["calibration_sigmas"] == {"range_scale": 0.02}


def test_unobservable_set_is_refused_by_the_params():
    log = simulate_seeded("arena", 1)
    with pytest.raises(ValidationError, match="not observable together"):
        params_class("ekf").from_log(log, calibrate=["travel_scale", "wheel_gauge",
                                                     "range_scale"])


# --- simulator ----------------------------------------------------------------------------
def short_calibration_scenario(steps: int = 300, calibrated: bool = True):
    scenario = load_scenario("arena_calibration")
    return dataclasses.replace(scenario, steps=steps,
                               calibration=scenario.calibration if calibrated else None)


def test_scenario_calibration_is_injected_and_recorded():
    scenario = short_calibration_scenario(50)
    log = simulate_seeded(scenario, 3)
    truth = log.info["calibration_truth"]
    assert truth["travel_scale"] == 1.05 and truth["range_offset"] == 40.0
    assert truth["bearing_offset"] == pytest.approx(math.radians(2.0))
    # the log declares the nominal constants
    assert log.motion == scenario.motion and log.sensor == scenario.sensor
    # the observations are the calibrated model's: removing the calibration leaves residuals
    # of the size of the sensor noise
    cal = Calibration(tuple(truth), np.zeros(len(truth)), np.ones(len(truth)), log.motion,
                      log.sensor)
    c = np.array([truth[n] for n in cal.names])
    c0 = np.array([nominal(n) for n in cal.names])
    real = log.truth_ids >= 0          # not clutter
    poses = np.c_[log.truth_xy, log.truth_heading][log.obs_step[real]]
    lms = log.landmarks[log.truth_ids[real]]
    z = log.obs_z[real]
    raw = z - cal.measure(poses, lms, c0)
    fixed = cal.true_observations(z, c) - cal.measure(poses, lms, c0)
    fixed[:, 1] = (fixed[:, 1] + np.pi) % (2 * np.pi) - np.pi
    assert np.std(fixed[:, 0]) < 1.5 * log.sensor.sigma_range < np.mean(np.abs(raw[:, 0]))
    assert abs(np.mean(fixed[:, 1])) < 0.2 * abs(np.mean(raw[:, 1]))


@pytest.mark.parametrize("table, key, match", [
    ({"translation_scale": 1.1}, "calibration.translation_scale", "differential_drive"),
    ({"range_scale": 3.0}, "calibration.range_scale", "< 2.0"),
    ({"bearing_offset_deg": 90.0}, "calibration.bearing_offset_deg", "<= 45"),
    ({"travel": 1.1}, "calibration.travel", "unknown key"),
])
def test_bad_calibration_table_names_the_key(table, key, match):
    import tomllib

    from comparisons.simulator.scenario import SCENARIO_DIR
    data = tomllib.loads((SCENARIO_DIR / "arena.toml").read_text())
    data["calibration"] = table
    with pytest.raises(ConfigError, match=rf"s\.toml: {key}: .*{match}"):
        parse_scenario(data, "s.toml")


# --- EKF-SLAM ----------------------------------------------------------------------------
def ekf_with_landmarks(names: list[str]) -> tuple[EKFSLAM, np.ndarray]:
    log = simulate_seeded(short_calibration_scenario(20), 2)
    params = params_class("ekf").from_log(log, calibrate=names)
    est = EKFSLAM(params, np.random.default_rng(0))
    for k in range(10):
        est.predict(log.controls[k])
        est.correct_known(log.observations(k), log.observation_truth(k))
    return est, log.controls[10]


def test_ekf_state_jacobians_with_calibration():
    names = ["travel_scale", "wheel_gauge", "range_offset", "bearing_offset"]
    est, u = ekf_with_landmarks(names)
    x = est.ekf.x.copy()
    assert len(x) == 3 + len(names) + 2 * est.num_landmarks and est.num_landmarks > 0
    for slot in range(est.num_landmarks):
        H = est.h_jacobian(x, slot)
        assert np.allclose(H, numeric_jacobian(lambda v, s=slot: est.hx(v, s), x,
                                               wrap_rows=(1,)), atol=1e-5)

    def step(v: np.ndarray) -> np.ndarray:
        est.ekf.x = v.copy()
        est.ekf.predict_x(u)
        return est.ekf.x.copy()

    F_num = numeric_jacobian(step, x, wrap_rows=(2,))
    est.ekf.x = x.copy()
    est.predict(u)
    assert np.allclose(est.ekf.F, F_num, atol=1e-5)
    # the calibration is constant: its rows of F are the identity, no process noise
    r = slice(3, 3 + len(names))
    assert np.array_equal(est.ekf.F[r], np.eye(len(x))[r])
    assert not est.ekf.Q[r].any()


def test_ekf_without_calibration_keeps_its_state():
    est, _ = ekf_with_landmarks([])
    assert len(est.ekf.x) == 3 + 2 * est.num_landmarks
    assert "calibration" not in est.finish().info


def test_ekf_recovers_injected_calibration():
    """arena_calibration (travel x1.05, range x1.03 + 40 mm, bearing +2 deg), 300 steps: every
    estimate within 3 sigma of the truth; with the errors removed, near nominal."""
    names = ["travel_scale", "range_scale", "range_offset", "bearing_offset"]
    for calibrated in (True, False):
        log = simulate_seeded(short_calibration_scenario(300, calibrated), 4)
        params = params_class("ekf").from_log(log, calibrate=names)
        trace = run_estimator(log, "ekf", params, np.random.default_rng(0))
        report = trace.final.info["calibration"]
        truth = log.info.get("calibration_truth", {})
        for name in names:
            r = report[name]
            true = truth.get(name, r["nominal"])
            assert abs(r["estimate"] - true) <= 3 * r["sigma"], (name, r, true)
            assert r["sigma"] < 0.2 * (1.0 if "scale" in name else
                                       {"range_offset": 20.0, "bearing_offset": 0.02}[name])


# --- GTSAM factors ------------------------------------------------------------------------
@pytest.mark.parametrize("motion, names, u", CASES + CHAIN_CASES)
def test_odometry_error_jacobians(motion, names, u):
    cal, c = calibration(motion, names)
    xa, xb = np.array([100.0, 50.0, 2.9]), np.array([140.0, 80.0, -3.0])
    _, Ja, Jb, Jc = odometry_error(cal, u, xa, xb, c)
    f = lambda a, b, v: odometry_error(cal, u, a, b, v)[0]  # noqa: E731
    assert np.allclose(Ja, numeric_jacobian(lambda v: f(v, xb, c), xa, wrap_rows=(2,)),
                       atol=1e-6)
    assert np.allclose(Jb, numeric_jacobian(lambda v: f(xa, v, c), xb, wrap_rows=(2,)),
                       atol=1e-6)
    assert np.allclose(Jc, numeric_jacobian(lambda v: f(xa, xb, v), c, wrap_rows=(2,)),
                       atol=1e-5)


@pytest.mark.parametrize("motion, names, u", CHAIN_CASES)
def test_a_chain_of_controls_is_the_composed_motion(motion, names, u):
    """One factor over m controls predicts the m calibrated moves in turn, and its covariance
    is that of the end pose when every control is noisy (sampled, at the prior mean)."""
    cal, c = calibration(motion, names)
    xa = np.array([100.0, 50.0, 2.9])
    x = xa
    for ui in u:
        x = cal.move(x, ui, c)
    assert np.allclose(predict_chain(cal, xa, u, c)[0], x)
    floor = (1e-9, 1e-9)
    assert np.array_equal(odometry_covariance(cal, u[:1], floor),
                          odometry_covariance(cal, u[0], floor))
    rng = np.random.default_rng(3)
    x = np.zeros((40_000, 3))
    for ui in u:
        x = cal.motion.move(x, cal.motion.sample_controls(ui, len(x), rng))
    x[:, 2] = (x[:, 2] + np.pi) % (2 * np.pi) - np.pi
    cov = odometry_covariance(cal, u, floor)
    # the sample covariance's standard error is about sqrt(S_ii S_jj / n) per entry
    d = np.sqrt(np.diag(cov))
    assert np.all(np.abs(np.cov(x.T) - cov) <= 6 * np.outer(d, d) / math.sqrt(len(x))
                  + 0.02 * np.abs(cov))


def test_observation_error_jacobians():
    cal, c = calibration(DD, DD_ALL)
    x, m, z = np.array([100.0, 50.0, 2.9]), np.array([-700.0, 400.0]), np.array([820.0, 0.1])
    _, Jx, Jm, Jc = observation_error(cal, z, x, m, c)
    assert np.allclose(Jx, numeric_jacobian(lambda v: observation_error(cal, z, v, m, c)[0], x,
                                            wrap_rows=(1,)), atol=1e-6)
    assert np.allclose(Jm, numeric_jacobian(lambda v: observation_error(cal, z, x, v, c)[0], m,
                                            wrap_rows=(1,)), atol=1e-6)
    assert np.allclose(Jc, numeric_jacobian(lambda v: observation_error(cal, z, x, m, v)[0], c,
                                            wrap_rows=(1,)), atol=1e-5)


def _whitened(factor: gtsam.CustomFactor, entries: list) -> np.ndarray:
    values = gtsam.Values()
    for key, value in zip(factor.keys(), entries, strict=True):
        values.insert(key, value)
    return factor.whitenedError(values)


@pytest.mark.parametrize("offset", [None, 30.0])
@pytest.mark.parametrize("motion, names, u", CASES + CHAIN_CASES)
def test_custom_factors_against_gtsam_numerical_derivative(motion, names, u, offset):
    """The CustomFactors' Jacobians (in GTSAM's tangent spaces, also with sensor-pose
    variables) against gtsam.utils.numerical_derivative of the whitened error."""
    cal, c = calibration(motion, names)
    pa, pb = gtsam.Pose2(100.0, 50.0, 2.9), gtsam.Pose2(140.0, 80.0, -3.0)
    m = np.array([-700.0, 400.0])
    factors = [(odometry_factor(X(0), X(1), C(0), cal, u, (0.2, 0.001), offset), [pa, pb, c]),
               (observation_factor(X(0), L(0), C(0), cal, np.array([820.0, 0.1]),
                                   offset=offset), [pa, m, c])]
    for factor, entries in factors:
        values = gtsam.Values()
        for key, value in zip(factor.keys(), entries, strict=True):
            values.insert(key, value)
        A = factor.linearize(values).jacobian()[0]
        e = lambda a, b, v, f=factor: _whitened(f, [a, b, v])  # noqa: E731
        numeric = np.hstack([numericalDerivative31(e, *entries),
                             numericalDerivative32(e, *entries),
                             numericalDerivative33(e, *entries)])
        assert np.allclose(A, numeric, atol=1e-4), factor


def test_batch_smoother_recovers_injected_calibration():
    """The calibrated GTSAM batch (oracle associations) on arena_calibration, 200 steps: every
    parameter within 3 sigma of the truth; and its trajectory beats the nominal models'."""
    from comparisons.metrics.trajectory import ate

    log = simulate_seeded(short_calibration_scenario(200), 1)
    names = ["travel_scale", "range_scale", "range_offset", "bearing_offset"]
    cal = Calibration.build(names, log.motion, log.sensor)
    res = smooth_with_calibration(log, cal, log.start_pose, log.start_cov, log.truth_ids)
    truth = log.info["calibration_truth"]
    for name in names:
        r = res.calibration[name]
        assert abs(r["estimate"] - truth[name]) <= 3 * r["sigma"], (name, r)
    plain = smooth_with_calibration(log, None, log.start_pose, log.start_cov, log.truth_ids)
    ate_cal = ate(log.truth_point_of(res.poses), log.truth_xy)
    ate_plain = ate(log.truth_point_of(plain.poses), log.truth_xy)
    assert ate_cal < 0.5 * ate_plain


def test_batch_calibration_sigma_comes_from_qr_where_cholesky_gives_up(monkeypatch):
    """The calibrated batch's marginals where Cholesky cannot take them (gtsam.Marginals
    raises GTSAM's indeterminate-system error): the calibration's covariance from QR, the same
    to round-off; any other GTSAM error is raised as it is."""
    import gtsam

    log = simulate_seeded(short_calibration_scenario(60), 1)
    cal = Calibration.build(["range_scale", "bearing_offset"], log.motion, log.sensor)
    ref = smooth_with_calibration(log, cal, log.start_pose, log.start_cov, log.truth_ids)

    def indeterminate(*args):
        raise RuntimeError("Indeterminate linear system detected (injected)")

    monkeypatch.setattr(gtsam, "Marginals", indeterminate)
    res = smooth_with_calibration(log, cal, log.start_pose, log.start_cov, log.truth_ids)
    assert np.all(np.linalg.eigvalsh(res.c_cov) > 0)
    np.testing.assert_allclose(res.c_cov, ref.c_cov, rtol=1e-6, atol=1e-15)
    monkeypatch.setattr(gtsam, "Marginals",
                        lambda *a: (_ for _ in ()).throw(RuntimeError("another error")))
    with pytest.raises(RuntimeError, match="another error"):
        smooth_with_calibration(log, cal, log.start_pose, log.start_cov, log.truth_ids)


# --- the Lego log -------------------------------------------------------------------------
@pytest.mark.parametrize("estimator, bound", [("ekf", 60.0), ("gtsam", 58.0)])
def test_lego_calibration_config(lego_log, estimator, bound):
    """data/configs/lego_calibration.toml: EKF-SLAM and the GTSAM smoother with the range scale
    estimated beat their uncalibrated rigid ATE (73 and 77 mm) on the Lego log, with the same
    map (6 landmarks, none spurious), and find the ranges short. (GTSAM's batch measures
    56.4 mm, its online estimate 46.9: data/configs/README.md.)"""
    from pathlib import Path

    from comparisons.config import load_config
    from comparisons.harness import score

    cfg = load_config(Path(__file__).resolve().parents[1] / "data" / "configs"
                      / "lego_calibration.toml")
    results = {}
    for calibrated in (False, True):
        params = build_params(lego_log, cfg, estimator)
        if not calibrated:
            params = params.replace(calibrate=[])
        trace = run_estimator(lego_log, estimator, params, np.random.default_rng(1))
        results[calibrated] = (score(lego_log, trace), trace.final.info.get("calibration"))
    (plain, _), (cal, report) = results[False], results[True]
    assert cal["ate_rmse"] <= bound < plain["ate_rmse"]
    assert (cal["landmarks"], cal["spurious"]) == (6, 0)
    r = report["range_scale"]
    assert r["estimate"] + 1.5 * r["sigma"] < 1.0
