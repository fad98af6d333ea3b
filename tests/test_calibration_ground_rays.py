"""The floor refined by range-noise-weighted least squares along the rays (``refine_plane_rays``)."""

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.ground import refine_plane, refine_plane_rays

# A D455-like depth camera (87 x 58 deg, 0.6-6 m, std 0.2 cm + 0.5 cm/m^2 r^2 along the ray), 2.3 m
# up, pitched down 10 deg, a wall 5.5 m ahead; the noise of a per-ray median of five frames.
STD, STD_QUADRATIC, MEDIAN_OF_5 = 0.002, 0.005, 0.56


def depth_floor(seed: int, *, height: float = 2.3, pitch_deg: float = -10.0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) of floor and wall in the sensor frame, is-floor (N,))."""
    rng = np.random.default_rng(seed)
    az = np.radians(np.linspace(-43.5, 43.5, 212))
    el = np.radians(np.linspace(-29.0, 29.0, 120) + pitch_deg)
    A, E = np.meshgrid(az, el)
    s_rays = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    t_floor = np.where(s_rays[:, 2] < -1e-3, height / np.maximum(-s_rays[:, 2], 1e-9), np.inf)
    t_wall = 5.5 / np.maximum(s_rays[:, 0], 1e-9)
    t = np.minimum(t_floor, t_wall)
    keep = (t > 0.6) & (t < 6.0)
    s_rays, t, floor = s_rays[keep], t[keep], (t_floor <= t_wall)[keep]
    r = t + MEDIAN_OF_5 * (STD + STD_QUADRATIC * t**2) * rng.standard_normal(len(t))
    return s_rays * r[:, None], floor


def start_plane(height: float, tilt_deg: float, offset: float) -> np.ndarray:
    """The true floor (normal +z, ``height`` below) tilted about y and moved, as RANSAC leaves it."""
    a = np.radians(tilt_deg)
    return np.array([np.sin(a), 0.0, np.cos(a), height + offset])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_range_weighted_refinement_within_1_cm_where_orthogonal_is_not(seed):
    points, floor = depth_floor(seed)
    start = start_plane(2.3, 0.4, 0.02)
    old, _, _ = refine_plane(points, start, distance_threshold=0.03)
    new, inliers, rms = refine_plane_rays(points, start, distance_threshold=0.03, range_std=STD,
                                          range_std_quadratic=STD_QUADRATIC)
    assert abs(old[3] - 2.3) > 0.01  # the far, noisy, clipped floor holds the orthogonal fit off
    assert abs(new[3] - 2.3) < 0.005
    assert np.degrees(np.arccos(new[2])) < 0.1
    assert inliers[floor].mean() > 0.5 and inliers[~floor].mean() < 0.02
    assert rms < 0.03


def test_constant_noise_agrees_with_orthogonal_least_squares():
    rng = np.random.default_rng(5)
    s_rays = rng.normal(size=(4000, 3))
    s_rays[:, 2] = -np.abs(s_rays[:, 2]) - 0.5
    s_rays /= np.linalg.norm(s_rays, axis=1, keepdims=True)
    t = 1.2 / -s_rays[:, 2]
    points = s_rays * (t + 0.003 * rng.standard_normal(len(t)))[:, None]
    start = start_plane(1.2, 0.5, 0.01)
    old, _, _ = refine_plane(points, start, distance_threshold=0.03)
    new, _, _ = refine_plane_rays(points, start, distance_threshold=0.03, range_std=0.003)
    assert new[3] == pytest.approx(1.2, abs=0.002) and old[3] == pytest.approx(new[3], abs=0.002)
    assert np.degrees(np.arccos(np.clip(new[:3] @ old[:3], -1, 1))) < 0.05


@pytest.mark.parametrize("std, quadratic", [(0.0, 0.0), (-0.01, 0.0), (float("nan"), 0.0), (0.01, -0.1)])
def test_bad_noise_model_is_refused(std, quadratic):
    points, _ = depth_floor(0)
    with pytest.raises(CalibrationError, match="range noise model"):
        refine_plane_rays(points, start_plane(2.3, 0.0, 0.0), distance_threshold=0.03, range_std=std,
                          range_std_quadratic=quadratic)
