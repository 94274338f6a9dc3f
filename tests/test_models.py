"""The shared motion and measurement models: every Jacobian against finite differences."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from finite_differences import numeric_jacobian
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators.models import (
    DifferentialDrive,
    OdometryIncrement,
    RangeBearingSensor,
    circular_mean,
    expected_measurement,
    inverse_jacobian_measurement,
    inverse_jacobian_pose,
    inverse_measurement,
    jacobian_landmark,
    jacobian_pose,
    measurement_residual,
    measurement_with_jacobians,
    wrap_angle,
)

floats = st.floats(-2000, 2000, allow_nan=False)
angles = st.floats(-np.pi, np.pi, allow_nan=False)
wheel = st.floats(-150, 150, allow_nan=False)


def test_wrap_angle_range():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-9, 0.0, 7.0])
    w = wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    assert w[1] == pytest.approx(-np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


def test_wrap_angle_stays_in_range_where_rounding_leaves_it():
    """Angles whose floor quotient rounds onto an integer (pi - 1 ulp, odd multiples of pi):
    the scalar path, the array path and FastSLAM's compiled kernel all give a value in
    [-pi, pi), the same one, equal to the angle modulo 2 pi."""
    from fastslam.kernel import _wrap

    edge = [np.nextafter(np.pi, 0.0), -13 * np.pi, 13 * np.pi, np.nextafter(-np.pi, 0.0),
            np.nextafter(-np.pi, -4.0), 1e6 * np.pi]
    edge += [np.nextafter(np.pi, 0.0) + 2 * np.pi * k for k in range(-30, 31)]
    arr = wrap_angle(np.array(edge))
    for x, w in zip(edge, arr, strict=True):
        scalar, compiled = float(wrap_angle(x)), float(_wrap(x))
        assert -np.pi <= w < np.pi and scalar == w == compiled, (x, w, scalar, compiled)
        assert np.sin(w) == pytest.approx(np.sin(x), abs=1e-9)
        assert np.cos(w) == pytest.approx(np.cos(x), abs=1e-9)
    assert float(wrap_angle(np.nextafter(np.pi, 0.0))) > 3.14   # pi - 1 ulp stays near pi


def test_circular_mean_across_the_cut():
    assert circular_mean(np.array([np.pi - 0.1, -np.pi + 0.1])) == pytest.approx(-np.pi, abs=1e-12)
    assert circular_mean(np.array([0.1, 0.3]), np.array([3.0, 1.0])) == pytest.approx(
        np.arctan2(3 * np.sin(0.1) + np.sin(0.3), 3 * np.cos(0.1) + np.cos(0.3)))


def lecture_g(state, control, w):
    """The IKG lecture's differential-drive model, written as in the lecture."""
    x, y, theta = state
    l, r = control
    alpha = (r - l) / w
    if alpha != 0.0:   # r != l as the lecture writes it, but a subnormal r - l underflows here
        rad = l / alpha
        return np.array([x + (rad + w / 2) * (np.sin(theta + alpha) - np.sin(theta)),
                         y + (rad + w / 2) * (-np.cos(theta + alpha) + np.cos(theta)),
                         (theta + alpha + np.pi) % (2 * np.pi) - np.pi])
    return np.array([x + l * np.cos(theta), y + l * np.sin(theta), theta])


@settings(max_examples=200, deadline=None)
@given(floats, floats, angles, wheel, wheel)
def test_differential_drive_matches_lecture_model(x, y, th, l, r):
    model = DifferentialDrive(155.0)
    got = model.move(np.array([x, y, th]), np.array([l, r]))
    want = lecture_g((x, y, th), (l, r), 155.0)
    assert np.allclose(got[:2], want[:2], atol=1e-6)
    assert abs(wrap_angle(got[2] - want[2])) < 1e-9


@pytest.mark.parametrize("control", [(10.0, 30.0), (25.0, 25.0), (25.0, 25.0 + 1e-7), (-5, 40),
                                     (0.0, 0.0), (100.0, -100.0)])
def test_differential_drive_jacobians(control):
    model = DifferentialDrive(155.0)
    pose = np.array([100.0, -50.0, 2.9])
    u = np.array(control)
    G = numeric_jacobian(lambda p: model.move(p, u), pose, wrap_rows=(2,))
    V = numeric_jacobian(lambda c: model.move(pose, c), u, wrap_rows=(2,))
    assert np.allclose(model.jacobian_state(pose, u), G, atol=1e-5)
    assert np.allclose(model.jacobian_control(pose, u), V, atol=1e-6)


@pytest.mark.parametrize("control", [(0.3, 0.02, 0.4), (0.0, 0.0, 0.0), (-0.1, 0.05, -3.0)])
def test_odometry_increment_jacobians(control):
    model = OdometryIncrement()
    pose = np.array([1.0, -2.0, -3.0])
    u = np.array(control)
    G = numeric_jacobian(lambda p: model.move(p, u), pose, wrap_rows=(2,))
    V = numeric_jacobian(lambda c: model.move(pose, c), u, wrap_rows=(2,))
    assert np.allclose(model.jacobian_state(pose, u), G, atol=1e-6)
    assert np.allclose(model.jacobian_control(pose, u), V, atol=1e-6)


def test_odometry_increment_composes_like_se2():
    model = OdometryIncrement()
    a, b = np.array([0.5, 0.1, 0.3]), np.array([0.2, -0.1, -0.5])
    start = np.array([1.0, 2.0, 0.7])
    two_steps = model.move(model.move(start, a), b)
    one_step = model.move(start, model.move(a, b))
    assert np.allclose(two_steps, one_step)


def test_motion_models_broadcast_over_particles():
    model = DifferentialDrive(155.0)
    poses = np.random.default_rng(0).normal(size=(7, 3)) * [100, 100, 1]
    u = np.array([12.0, 20.0])
    batched = model.move(poses, u)
    assert batched.shape == (7, 3)
    for p, b in zip(poses, batched, strict=True):
        assert np.allclose(model.move(p, u), b)
    assert model.jacobian_state(poses, u).shape == (7, 3, 3)
    assert model.jacobian_control(poses, u).shape == (7, 3, 2)
    assert model.control_covariance(np.tile(u, (7, 1))).shape == (7, 2, 2)


def test_control_covariance_formula():
    M = DifferentialDrive(155.0, 0.35, 0.6).control_covariance(np.array([10.0, 30.0]))
    assert M[0, 0] == pytest.approx((0.35 * 10) ** 2 + (0.6 * -20) ** 2)
    assert M[1, 1] == pytest.approx((0.35 * 30) ** 2 + (0.6 * -20) ** 2)
    assert M[0, 1] == 0


def test_sample_controls_uses_the_generator():
    model = DifferentialDrive(155.0)
    u = np.array([10.0, 30.0])
    a = model.sample_controls(u, 20000, np.random.default_rng(3))
    b = model.sample_controls(u, 20000, np.random.default_rng(3))
    assert np.array_equal(a, b)
    assert np.allclose(np.cov(a.T), model.control_covariance(u), rtol=0.05, atol=1.0)


POSES = [np.array([-30.0, 0.0, 0.0]), np.array([120.0, -40.0, 2.5]), np.array([0.0, 0.0, -3.1])]
LANDMARKS = [np.array([500.0, -500.0]), np.array([-800.0, 300.0]), np.array([50.0, 900.0])]


@pytest.mark.parametrize("offset", [0.0, 30.0])
@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("lm", LANDMARKS)
def test_measurement_jacobians(offset, pose, lm):
    Hx = numeric_jacobian(lambda p: expected_measurement(p, lm, offset), pose, wrap_rows=(1,))
    Hm = numeric_jacobian(lambda m: expected_measurement(pose, m, offset), lm, wrap_rows=(1,))
    assert np.allclose(jacobian_pose(pose, lm, offset), Hx, atol=1e-6)
    assert np.allclose(jacobian_landmark(pose, lm, offset), Hm, atol=1e-9)


@pytest.mark.parametrize("offset", [0.0, 30.0])
@pytest.mark.parametrize("pose", POSES)
def test_measurement_with_jacobians_is_h_and_both_jacobians(offset, pose):
    lms = np.array(LANDMARKS)                                   # (3, 2), broadcast against pose
    z, Hx, Hm = measurement_with_jacobians(pose, lms, offset)
    np.testing.assert_allclose(z, expected_measurement(pose, lms, offset), rtol=1e-15, atol=1e-12)
    np.testing.assert_allclose(Hx, jacobian_pose(pose, lms, offset), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Hm, jacobian_landmark(pose, lms, offset), rtol=1e-12, atol=1e-15)
    for k, lm in enumerate(LANDMARKS):
        num = numeric_jacobian(lambda p, lm=lm: expected_measurement(p, lm, offset), pose,
                               wrap_rows=(1,))
        assert np.allclose(Hx[k], num, atol=1e-6)


@pytest.mark.parametrize("offset", [0.0, 30.0])
@pytest.mark.parametrize("pose", POSES)
def test_inverse_measurement_and_jacobians(offset, pose):
    z = np.array([700.0, -0.8])
    m = inverse_measurement(pose, z, offset)
    assert np.allclose(expected_measurement(pose, m, offset), z)
    Jx = numeric_jacobian(lambda p: inverse_measurement(p, z, offset), pose)
    Jz = numeric_jacobian(lambda zz: inverse_measurement(pose, zz, offset), z)
    assert np.allclose(inverse_jacobian_pose(pose, z, offset), Jx, atol=1e-5)
    assert np.allclose(inverse_jacobian_measurement(pose, z, offset), Jz, atol=1e-5)
    # h^-1 is the inverse of h in the landmark: its Jacobian is H_m^-1
    assert np.allclose(inverse_jacobian_measurement(pose, z, offset) @ jacobian_landmark(pose, m, offset),
                       np.eye(2), atol=1e-9)


def test_measurement_broadcasts_particles_by_landmarks():
    poses = np.stack(POSES)[:, None, :]          # (3, 1, 3)
    lms = np.stack(LANDMARKS)[None, :, :]        # (1, 3, 2)
    z = expected_measurement(poses, lms, 30.0)
    assert z.shape == (3, 3, 2)
    assert jacobian_pose(poses, lms, 30.0).shape == (3, 3, 2, 3)
    assert jacobian_landmark(poses, lms, 30.0).shape == (3, 3, 2, 2)
    for i, p in enumerate(POSES):
        for j, m in enumerate(LANDMARKS):
            assert np.allclose(z[i, j], expected_measurement(p, m, 30.0))


def test_residual_wraps_bearing():
    dz = measurement_residual(np.array([10.0, 3.1]), np.array([9.0, -3.1]))
    assert dz[0] == pytest.approx(1.0)
    assert dz[1] == pytest.approx(6.2 - 2 * np.pi)


@pytest.mark.parametrize(("spec", "key"), [
    ({"wheel_gauge": 155.0}, "motion.model"),
    ({"model": "hover"}, "motion.model"),
    ({"model": "differential_drive", "wheel_gage": 155.0}, "motion.wheel_gage"),
    ({"model": "differential_drive"}, "motion.wheel_gauge"),
    ({"model": "differential_drive", "wheel_gauge": 0.0}, "motion.wheel_gauge"),
    ({"model": "odometry_increment", "k_along": -0.1}, "motion.k_along"),
    ({"model": "odometry_increment", "k_along": float("nan")}, "motion.k_along"),
])
def test_motion_spec_names_the_key(spec, key):
    from comparisons.errors import ConfigError
    from comparisons.schema import check_value
    from estimators.models.motion import MotionSpec

    with pytest.raises(ConfigError) as info:
        check_value(MotionSpec, spec, "f.toml", "motion")
    assert info.value.key == key
    assert str(info.value).startswith(f"f.toml: {key}: ")


def test_motion_spec_of_a_model_builds():
    from estimators.models import motion_model_from_dict

    for model in (DifferentialDrive(155.0), OdometryIncrement()):
        assert motion_model_from_dict(model.to_dict()) == model


# ------------------------------------------------------------------ validated constants

SENSOR = {"offset": 30.0, "sigma_range": 200.0, "sigma_bearing": 0.26}


@pytest.mark.parametrize("value", [float("nan"), 0.0, 1e-300, 1e300, -1.0, float("inf")])
@pytest.mark.parametrize("key", ["sigma_range", "sigma_bearing"])
def test_sensor_sigma_out_of_range_is_rejected(key, value):
    from pydantic import ValidationError

    with pytest.raises(ValidationError) as info:
        RangeBearingSensor(**{**SENSOR, key: value})
    assert info.value.errors()[0]["loc"] == (key,)


@pytest.mark.parametrize(("fov_min", "fov_max"), [(1.0, 0.5), (0.5, 0.5), (-4.0, 1.0),
                                                  (-1.0, 4.0)])
def test_sensor_field_of_view_must_be_ordered_within_pi(fov_min, fov_max):
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        RangeBearingSensor(**SENSOR, fov_min=fov_min, fov_max=fov_max)
    good = RangeBearingSensor(**SENSOR)
    with pytest.raises(ValidationError):  # every construction path checks, replace too
        dataclasses.replace(good, fov_min=fov_min, fov_max=fov_max)


def test_inverted_field_of_view_names_fov_min():
    from comparisons.errors import ConfigError
    from comparisons.schema import check_value, replaced

    with pytest.raises(ConfigError) as info:
        check_value(RangeBearingSensor, {**SENSOR, "fov_min": 1.0, "fov_max": -1.0}, "x", "sensor")
    assert info.value.key == "sensor.fov_min"
    with pytest.raises(ConfigError) as info:
        replaced(RangeBearingSensor(**SENSOR), {"sigma_range": 0.0}, "run.toml", ["sensor"])
    assert str(info.value).startswith("run.toml: sensor.sigma_range: must be >= 1e-09")
    with pytest.raises(ConfigError) as info:
        replaced(RangeBearingSensor(**SENSOR), {"sigma": 1.0}, "run.toml", ["sensor"])
    assert info.value.key == "sensor.sigma"


def test_validated_constants_stay_plain_frozen_dataclasses():
    import pickle

    s = RangeBearingSensor(30, 200, 0.26, max_range=1800)
    assert s == RangeBearingSensor(30.0, 200.0, 0.26, max_range=1800.0)
    assert hash(s) == hash(RangeBearingSensor(30.0, 200.0, 0.26, max_range=1800.0))
    assert type(s.offset) is float and s.max_range == 1800.0
    assert RangeBearingSensor(**SENSOR).max_range == math.inf
    assert pickle.loads(pickle.dumps(s)) == s
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.offset = 1.0  # type: ignore[misc]
    d = DifferentialDrive(155.0)
    assert dataclasses.replace(d, motion_factor=0.1) == DifferentialDrive(155.0, 0.1)
    assert {d, DifferentialDrive(155.0)} == {d}


@pytest.mark.parametrize(("make", "key"), [
    (lambda: DifferentialDrive(wheel_gauge=0.0), "wheel_gauge"),
    (lambda: DifferentialDrive(wheel_gauge=155.0, motion_factor=-0.1), "motion_factor"),
    (lambda: DifferentialDrive(wheel_gauge=155.0, turn_factor=float("inf")), "turn_factor"),
    (lambda: OdometryIncrement(s_xy=float("nan")), "s_xy"),
    (lambda: OdometryIncrement(k_turn=True), "k_turn"),
    (lambda: OdometryIncrement(k_turn="0.1"), "k_turn"),
])
def test_motion_constants_are_checked_on_construction(make, key):
    from pydantic import ValidationError

    with pytest.raises(ValidationError) as info:
        make()
    assert info.value.errors()[0]["loc"] == (key,)
