"""The alignment and the map matching on a failed estimator's output: NaN, inf and 1e308 poses or
landmarks give NaN / spurious results, never an exception (comparisons/metrics/alignment.py)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from comparisons.metrics import RigidTransform2D, align_rigid, ate, match_map, rpe


def square_path(n: int = 20) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, 2 * np.pi, n)
    truth = np.column_stack([1000 * np.cos(t), 800 * np.sin(t)])
    R = RigidTransform2D(0.3, np.array([50.0, -20.0]))
    return R.apply(truth), truth


@pytest.mark.parametrize("bad, with_scale", [(1e308, False), (-1e308, False), (1e308, True),
                                             (1e200, True)])
def test_alignment_of_an_overflowing_pose_is_undefined(bad, with_scale):
    est, truth = square_path()
    est[5] = [bad, 3.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning escapes either
        tf = align_rigid(est, truth, with_scale=with_scale)
    assert not tf.is_defined
    assert np.all(np.isnan(tf.apply(est)))
    assert math.isnan(ate(est, truth, tf))


@pytest.mark.parametrize("bad", [-1e300, 1e200, 1e150])
def test_alignment_of_a_huge_but_summable_pose_is_finite(bad):
    """No overflow in the sums: a defined (if useless) transform, and the ATE says how bad."""
    est, truth = square_path()
    est[5] = [bad, 3.0]
    tf = align_rigid(est, truth)
    assert tf.is_defined
    with np.errstate(over="ignore"):
        assert ate(est, truth, tf) > 1e100


@pytest.mark.parametrize("fill", [np.nan, np.inf, -np.inf])
def test_alignment_of_a_path_without_two_finite_poses_is_undefined(fill):
    est, truth = square_path()
    est[:] = fill
    est[3] = [1.0, 2.0]  # one finite pose is not enough
    tf = align_rigid(est, truth)
    assert not tf.is_defined
    assert math.isnan(ate(est, truth)) and math.isnan(rpe(est, truth, 5))


def test_a_few_nan_poses_are_left_out_as_before():
    est, truth = square_path()
    clean = align_rigid(est, truth)
    est[[2, 7]] = np.nan
    tf = align_rigid(est, truth)
    assert tf.is_defined
    assert tf.angle == pytest.approx(clean.angle, abs=1e-12)


def test_scaled_alignment_of_equal_points_still_raises_value_error():
    _, truth = square_path()
    with pytest.raises(ValueError, match="not all equal"):
        align_rigid(np.zeros_like(truth), truth, with_scale=True)


TRUTH = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan, 1e308, -1e308])
def test_map_matching_with_a_non_finite_or_huge_landmark(bad):
    est = TRUTH + 10.0
    est = np.vstack([est, [[bad, 5.0]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = match_map(est, TRUTH, gate=300.0)
    assert sorted(m.pairs[:, 0].tolist()) == [0, 1, 2]
    assert m.spurious == 1 and m.duplicates == 0 and m.missed == 0
    assert m.rmse == pytest.approx(math.hypot(10.0, 10.0))


def test_map_matching_of_an_all_nan_map_matches_nothing():
    m = match_map(np.full((4, 2), np.nan), TRUTH, gate=300.0)
    assert len(m.pairs) == 0 and m.spurious == 4 and m.missed == 3 and math.isnan(m.rmse)


def test_map_matching_through_an_undefined_alignment_matches_nothing():
    m = match_map(TRUTH + 1.0, TRUTH, gate=300.0, transform=RigidTransform2D.undefined())
    assert len(m.pairs) == 0 and m.spurious == 3 and m.missed == 3 and math.isnan(m.rmse)


def test_map_matching_with_finite_distances_near_the_largest_double():
    """Finite distances whose forbidden-pair cost would overflow still give a feasible problem."""
    est = np.vstack([TRUTH + 10.0, [[1e305, 0.0]]])
    m = match_map(est, TRUTH, gate=300.0)
    assert m.spurious == 1 and len(m.pairs) == 3
