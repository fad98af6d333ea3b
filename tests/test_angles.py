"""model.angles.atan2 (the per-frame path's float32 arctan2) against numpy's float64 arctan2."""

import numpy as np
import pytest

from model.angles import atan2, atan2_naive

TOLERANCE = 3.2e-7  # rad: the module's stated bound (about one float32 step at pi)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 30.0, 1e4])
def test_matches_arctan2_on_random_points(scale):
    xy = (np.random.default_rng(1).normal(size=(200_000, 2)) * scale).astype(np.float32)
    err = np.abs(atan2(xy[:, 1], xy[:, 0]).astype(np.float64) - atan2_naive(xy[:, 1], xy[:, 0]))
    assert err.max() <= TOLERANCE


def test_matches_arctan2_around_the_circle_and_at_the_octant_seams():
    t = np.linspace(-np.pi, np.pi, 400_001)
    t = np.r_[t, np.arange(-4, 5) * np.pi / 4]  # the axes and diagonals, where the octant changes
    x, y = np.cos(t).astype(np.float32), np.sin(t).astype(np.float32)
    got = atan2(y, x)
    assert got.dtype == np.float32 and got.shape == t.shape
    assert np.abs(got - atan2_naive(y, x)).max() <= TOLERANCE


def test_hand_made_cases_with_known_answers():
    y = np.array([0.0, 1.0, 1.0, 0.0, -1.0, 1.0, 0.0, -0.0, -0.0, 0.0], np.float32)
    x = np.array([1.0, 1.0, 0.0, -1.0, -1.0, -1.0, 0.0, 1.0, -1.0, 0.0], np.float32)
    want = np.array([0.0, np.pi / 4, np.pi / 2, np.pi, -3 * np.pi / 4, 3 * np.pi / 4, 0.0, -0.0, -np.pi, 0.0])
    got = atan2(y, x)
    np.testing.assert_allclose(got, want, atol=TOLERANCE, rtol=0)
    assert np.array_equal(np.signbit(got), np.signbit(want))  # -0.0 and -pi as arctan2 has them


def test_non_finite_inputs():
    nan, inf = np.float32(np.nan), np.float32(np.inf)
    y = np.array([nan, 1.0, inf, -inf, 0.0, inf, -inf, inf, -inf], np.float32)
    x = np.array([1.0, nan, 0.0, 5.0, inf, inf, inf, -inf, -inf], np.float32)
    got = atan2(y, x)
    assert np.isnan(got[:2]).all()  # a missing return stays invalid
    np.testing.assert_allclose(got[2:], atan2_naive(y[2:], x[2:]), atol=TOLERANCE, rtol=0)
