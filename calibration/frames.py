"""Empty-room frames as calibration reads them: (N, 3) sensor points, checked once.

The helpers every model of this package shares (background, spherical bins, pattern estimation,
segmentation, the policy): the shape check, which rows are returns, the squared ranges, and one
frame of a fixed pattern's frames taken ray by ray.
"""

from __future__ import annotations

import numpy as np

from calibration.errors import CalibrationError


def as_points(points, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CalibrationError(f"{what} has shape {points.shape}, expected (N, 3) points")
    return points


def squared_ranges(points: np.ndarray) -> np.ndarray:
    """(N,) squared distance from the sensor of each row of ``points`` (N, 3), in their dtype;
    non-finite where a coordinate is. A matrix-vector product: a quarter of einsum's cost."""
    return (points * points) @ np.ones(3, dtype=points.dtype)


def finite_rows(points: np.ndarray) -> np.ndarray:
    """Rows that are finite and not the (0, 0, 0) many drivers write for 'no return'."""
    ok = np.isfinite(points).all(axis=1)
    ok[ok] = np.abs(points[ok]).sum(axis=1) > 1e-9
    return ok


def frames_list(frames) -> list[np.ndarray]:
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        frames = [frames]
    frames = [as_points(f, f"background frame {i}") for i, f in enumerate(frames)]
    if not frames:
        raise CalibrationError("no empty frames given for the background model")
    return frames


def check_keys(arrays, keys, what: str) -> None:
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise CalibrationError(f"{what} is missing arrays {missing}")


def mean_frame(frames) -> np.ndarray:
    """One frame (M, 3) float32 of a fixed pattern's frames taken ray by ray: each direction's
    median range (the same pixel or beam returns along the same ray every frame, so F frames cut
    the range noise by about sqrt(F); the median, not the mean, so a person crossing a ray in a
    few of the frames does not drag it off the floor)."""
    p = np.concatenate([f[finite_rows(f)] for f in frames_list(frames)]).astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    keep = r > 0
    p, r = p[keep], r[keep]
    d = p / r[:, None]
    _, ray = np.unique(np.round(d * 2e4).astype(np.int64), axis=0, return_inverse=True)  # 0.003 deg
    ray = ray.ravel()
    order = np.lexsort((r, ray))
    ray, r, d = ray[order], r[order], d[order]
    starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
    counts = np.diff(np.r_[starts, len(ray)])
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2  # the middle one or two
    median_r = 0.5 * (r[lo] + r[hi])
    return (d[lo] * median_r[:, None]).astype(np.float32)
