"""Ground plane and the sensor->world transform it defines.

The floor is found by RANSAC (Open3D's ``segment_plane``) over one or several frames in the sensor's
own frame. A scene holds more planes than the floor (walls, table tops, a ceiling, the flat front of
a person), so planes are peeled off one at a time: each RANSAC plane's inliers are removed and the
search goes on. Every plane whose normal lies within ``max_tilt`` of the sensor's up axis and which
lies below the sensor is a floor candidate; the floor is the lowest candidate that is large enough
(``min_inliers`` points spread over ``min_extent`` square metres). The winner is then refined by
least squares on its inliers with a threshold that shrinks to the observed residual spread, so the
RANSAC plane's slack (its ``distance_threshold``) does not bias the normal.

With a range-noise model (``range_std`` + ``range_std_quadratic`` * r², a profile's, std along the
ray) the refinement is the maximum-likelihood plane for noise along the ray instead
(``refine_plane_rays``): each ray's inverse range is linear in the plane, and each is weighted by
the inverse of its noise variance. Orthogonal least squares on such a cloud is biased, not only
noisy: a depth camera's floor 6 m away is 18 cm noisy along rays that graze it, the noise's slant
component tilts the fitted normal towards the far points (the plane pivots about the centroid,
a metre or more under the sensor's feet), and the 3-sigma clip, which cuts the far points' wide
tails but not the near points', adds to it (D455: up to 1.2 cm of height error; see
docs/calibration.md).

Calibrated world frame (docs/interfaces.md): +y up, floor at y = 0, origin on the floor directly
under the sensor, +z the sensor's forward axis projected on the floor, x = y × z (the sensor's left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from calibration.errors import CalibrationError

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields, not objects
class GroundEstimate:
    """The floor and the sensor pose it implies.

    ``plane`` (4,) is (a, b, c, d) in the sensor frame with a unit normal pointing up, such that
    a*x + b*y + c*z + d = 0 on the floor and ``d`` is the sensor's height above it.
    ``T_world_sensor`` (4, 4) maps sensor coordinates to the calibrated world. ``height`` metres,
    ``pitch`` radians (elevation of the sensor's forward axis, positive looking up), ``roll`` radians
    (rotation about the forward axis, positive when the sensor's left side is raised).
    """

    plane: np.ndarray
    T_world_sensor: np.ndarray
    height: float
    pitch: float
    roll: float
    n_inliers: int
    rms: float


def _plane_fit(points: np.ndarray) -> np.ndarray:
    """Least-squares plane (a, b, c, d), unit normal, through ``points`` (N, 3)."""
    centroid = points.mean(axis=0)
    # The smallest right singular vector of the centred cloud is the normal.
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return np.concatenate([normal, [-normal @ centroid]])


def _orient_up(plane: np.ndarray, s_up: np.ndarray) -> np.ndarray:
    return -plane if plane[:3] @ s_up < 0 else plane


def refine_plane(
    points: np.ndarray, plane: np.ndarray, *, distance_threshold: float, iterations: int = 5
) -> tuple[np.ndarray, np.ndarray, float]:
    """Iterated least squares on the points near ``plane``.

    Each pass refits on the points within the current threshold, then sets the threshold to three
    robust standard deviations of those residuals (never above ``distance_threshold``, never below
    5 mm), so a loose RANSAC threshold that catches the bottoms of walls and feet does not tilt the
    result. Returns (plane (4,), inlier mask (N,), rms of the inlier residuals).
    """
    threshold = distance_threshold
    inliers = np.abs(points @ plane[:3] + plane[3]) < threshold
    for _ in range(iterations):
        if inliers.sum() < 3:
            break
        new_plane = _plane_fit(points[inliers])
        if new_plane[:3] @ plane[:3] < 0:
            new_plane = -new_plane
        plane = new_plane
        residual = points @ plane[:3] + plane[3]
        spread = 1.4826 * np.median(np.abs(residual[inliers]))
        threshold = float(np.clip(3.0 * spread, 0.005, distance_threshold))
        inliers = np.abs(residual) < threshold
    residual = points[inliers] @ plane[:3] + plane[3]
    rms = float(np.sqrt(np.mean(residual**2))) if inliers.any() else float("nan")
    return plane, inliers, rms


def _ray_plane_fit(
    s_rays: np.ndarray, inv_range: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """Weighted least-squares plane (a, b, c, d), unit normal, from rays (N, 3) unit and their
    inverse ranges (N,): on the plane n.p + d = 0, p = r u, so 1 / r = q.u with q = -n / d, linear
    in q with the ray directions exact (the noise is all in the range)."""
    sw = np.sqrt(weights)[:, None]
    q, *_ = np.linalg.lstsq(s_rays * sw, inv_range * sw[:, 0], rcond=None)  # (3,)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        return np.full(4, np.nan)
    return np.concatenate([-q / norm, [1.0 / norm]])


def refine_plane_rays(
    points: np.ndarray,
    plane: np.ndarray,
    *,
    distance_threshold: float,
    range_std: float,
    range_std_quadratic: float = 0.0,
    iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray, float]:
    """``refine_plane`` for points (N, 3) whose noise is along the ray from the sensor (origin), with
    std ``range_std + range_std_quadratic * r**2`` (m) at range r.

    Each pass fits 1 / r = q.u (``_ray_plane_fit``) on the inliers, weighted by 1 / var(1 / r) =
    r*^4 / std(r*)^2 at the range r* the current plane predicts along the ray (the predicted, not
    the measured range, so a weight does not depend on its own noise). A point is an inlier when
    its range residual is within three robust standard deviations of the normalised residuals
    (residual / std(r*)), so the overall noise level may differ from the model's (a per-ray median
    of several frames, a noisier unit): only the model's shape matters. The first pass takes the
    points within ``distance_threshold`` of ``plane``; the threshold never falls below 5 mm of
    range, nor is an inlier farther from the plane than ``distance_threshold``. It stops when the
    inliers stop changing (a far floor's clipped tails move the plane slowly: 8 passes left a D455
    floor 0.35 cm off where 20 reach 0.02 cm) or after ``iterations`` passes. Returns (plane (4,),
    inlier mask (N,), rms of the inliers' distances to the plane).
    """
    if not (np.isfinite(range_std) and range_std > 0) or not (
        np.isfinite(range_std_quadratic) and range_std_quadratic >= 0
    ):
        raise CalibrationError(
            f"range noise model must have range_std > 0 and range_std_quadratic >= 0, got "
            f"{range_std!r}, {range_std_quadratic!r}"
        )
    r = np.linalg.norm(points, axis=1)  # (N,)
    ok = r > 1e-6
    s_rays = np.where(ok[:, None], points / np.maximum(r, 1e-6)[:, None], 0.0)  # (N, 3)
    inliers = ok & (np.abs(points @ plane[:3] + plane[3]) < distance_threshold)
    for _ in range(iterations):
        if inliers.sum() < 3:
            break
        # predicted range along each inlier ray; the rays of inliers all meet the plane ahead
        cos = -(s_rays[inliers] @ plane[:3])  # (I,) = d / r*
        r_pred = plane[3] / np.maximum(cos, 1e-6)
        std = range_std + range_std_quadratic * np.square(r_pred)
        new_plane = _ray_plane_fit(s_rays[inliers], 1.0 / r[inliers], r_pred**4 / np.square(std))
        if not np.isfinite(new_plane).all():
            break
        plane = new_plane
        cos = -(s_rays @ plane[:3])  # (N,)
        meets = ok & (cos > 1e-6)
        r_pred = np.where(meets, plane[3] / np.maximum(cos, 1e-6), np.inf)
        std = range_std + range_std_quadratic * np.square(np.where(meets, r_pred, 0.0))
        z = np.where(meets, (r - r_pred) / std, np.inf)  # (N,) normalised range residual
        spread = 1.4826 * np.median(np.abs(z[inliers & meets])) if (inliers & meets).any() else np.inf
        new_inliers = meets & (np.abs(z) * std < np.maximum(3.0 * spread * std, 0.005))
        # and never farther from the plane than the RANSAC threshold: 3 sigmas of a far floor's range
        # noise (30-50 cm at 5-6 m on a D455) would take in the walls' bottom 10 cm, and a ray nearly
        # parallel to the floor meets it so far away that any wall it hit would pass
        new_inliers &= np.abs(points @ plane[:3] + plane[3]) < distance_threshold
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    residual = points[inliers] @ plane[:3] + plane[3]
    rms = float(np.sqrt(np.mean(residual**2))) if inliers.any() else float("nan")
    return plane, inliers, rms


def _in_plane_extent(points: np.ndarray, normal: np.ndarray) -> float:
    """Area (m²) of the 5-95 percentile box of ``points`` (N, 3) projected on the plane."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    uv = points @ np.stack([u, v], axis=1)  # (N, 2)
    lo, hi = np.percentile(uv, [5.0, 95.0], axis=0)
    return float(np.prod(hi - lo))


def transform_from_plane(
    plane: np.ndarray,
    *,
    s_forward: np.ndarray = (1.0, 0.0, 0.0),
) -> np.ndarray:
    """T_world_sensor (4, 4) for a floor ``plane`` (4,) given in the sensor frame (normal up).

    World y is the floor normal, world z the sensor's forward axis projected on the floor, world x =
    y × z, and the sensor sits at (0, height, 0).
    """
    s_forward = np.asarray(s_forward, dtype=np.float64)
    normal = plane[:3] / np.linalg.norm(plane[:3])
    height = plane[3] / np.linalg.norm(plane[:3])
    z_axis = s_forward - (s_forward @ normal) * normal
    norm = np.linalg.norm(z_axis)
    if norm < 1e-3:
        raise CalibrationError(
            f"the sensor's forward axis {s_forward.tolist()} is perpendicular to the floor "
            f"(normal {np.round(normal, 4).tolist()}): no heading can be defined"
        )
    z_axis /= norm
    x_axis = np.cross(normal, z_axis)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_axis, normal, z_axis])  # rows: world axes in sensor coordinates
    T[:3, 3] = (0.0, height, 0.0)
    return T


def _finite_points(frames) -> np.ndarray:
    if isinstance(frames, np.ndarray):
        frames = [frames]
    chunks = []
    for i, frame in enumerate(frames):
        frame = np.asarray(frame, dtype=np.float64)
        if frame.ndim != 2 or frame.shape[1] != 3:
            raise CalibrationError(f"frame {i} has shape {frame.shape}, expected (N, 3) points")
        frame = frame[np.isfinite(frame).all(axis=1)]
        # Many drivers write (0, 0, 0) for a beam with no return.
        chunks.append(frame[np.linalg.norm(frame, axis=1) > 1e-6])
    if not chunks:
        raise CalibrationError("no frames given for the ground estimate")
    return np.concatenate(chunks, axis=0)


def estimate_ground(
    frames,
    *,
    distance_threshold: float = 0.03,
    ransac_n: int = 3,
    num_iterations: int = 500,
    voxel_size: float = 0.05,
    max_tilt: float = np.deg2rad(50.0),
    min_inliers: int = 200,
    min_extent: float = 0.5,
    max_planes: int = 8,
    s_up=(0.0, 0.0, 1.0),
    s_forward=(1.0, 0.0, 0.0),
    seed: int = 0,
    range_std: float | None = None,
    range_std_quadratic: float = 0.0,
) -> GroundEstimate:
    """Find the floor in ``frames`` (list of (N, 3) sensor-frame points) and the sensor pose.

    ``max_tilt`` (radians) bounds the angle between the floor normal and the sensor's up axis
    ``s_up``; ``min_inliers`` counts points of the ``voxel_size`` downsampled cloud (one per voxel,
    so a near floor does not outvote a far one by sheer density); ``min_extent`` m² is the smallest
    floor patch accepted. ``range_std`` (m) and ``range_std_quadratic`` (m/m²), when given, are the
    sensor's range noise along the ray, std ``range_std + range_std_quadratic * r**2``: the plane
    is then refined by ``refine_plane_rays`` (weighted by each ray's noise), else by orthogonal
    least squares (``refine_plane``). Raises ``CalibrationError`` when no floor is in view.
    """
    s_up = np.asarray(s_up, dtype=np.float64)
    s_up = s_up / np.linalg.norm(s_up)
    s_points = _finite_points(frames)  # (P, 3)
    if len(s_points) < max(min_inliers, ransac_n):
        raise CalibrationError(
            f"no floor in view: only {len(s_points)} finite points, need at least {min_inliers}"
        )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s_points))
    if voxel_size > 0:
        cloud = cloud.voxel_down_sample(voxel_size)
    o3d.utility.random.seed(seed)

    candidates = []  # (height, plane)
    rejected = []
    remaining = cloud
    for _ in range(max_planes):
        if len(remaining.points) < max(min_inliers, ransac_n):
            break
        plane, inlier_idx = remaining.segment_plane(
            distance_threshold=distance_threshold, ransac_n=ransac_n, num_iterations=num_iterations
        )
        if len(inlier_idx) < min_inliers:
            break
        plane = _orient_up(np.asarray(plane, dtype=np.float64), s_up)
        plane /= np.linalg.norm(plane[:3])
        inlier_points = np.asarray(remaining.points)[inlier_idx]
        tilt = float(np.arccos(np.clip(plane[:3] @ s_up, -1.0, 1.0)))
        extent = _in_plane_extent(inlier_points, plane[:3])
        if tilt <= max_tilt and plane[3] > 0 and extent >= min_extent:
            candidates.append((plane[3], plane))
        else:
            rejected.append(
                f"tilt {np.rad2deg(tilt):.1f}°, height {plane[3]:+.2f} m, "
                f"{len(inlier_idx)} pts, {extent:.2f} m²"
            )
        remaining = remaining.select_by_index(inlier_idx, invert=True)

    if not candidates:
        seen = "; ".join(rejected) if rejected else "no plane"
        raise CalibrationError(
            f"no floor in view: no plane within {np.rad2deg(max_tilt):.0f}° of the sensor's up axis "
            f"{s_up.tolist()}, below the sensor, with >= {min_inliers} points over >= {min_extent} m² "
            f"(planes seen: {seen})"
        )
    # Table tops and beds are floor-like too, but always above the floor.
    _, plane = max(candidates, key=lambda c: c[0])
    if range_std is None:
        plane, inliers, rms = refine_plane(s_points, plane, distance_threshold=distance_threshold)
    else:
        plane, inliers, rms = refine_plane_rays(s_points, plane, distance_threshold=distance_threshold,
                                                range_std=range_std, range_std_quadratic=range_std_quadratic)
    plane = _orient_up(plane, s_up)
    if plane[3] <= 0:
        raise CalibrationError(f"refined floor plane {plane.tolist()} is not below the sensor")

    T = transform_from_plane(plane, s_forward=s_forward)
    s_normal = plane[:3]
    s_left = np.cross(s_up, np.asarray(s_forward, dtype=np.float64))
    pitch = float(np.arcsin(np.clip(s_normal @ np.asarray(s_forward, dtype=np.float64), -1.0, 1.0)))
    roll = float(np.arctan2(s_normal @ s_left, s_normal @ s_up))
    return GroundEstimate(
        plane=plane,
        T_world_sensor=T,
        height=float(plane[3]),
        pitch=pitch,
        roll=roll,
        n_inliers=int(inliers.sum()),
        rms=rms,
    )
