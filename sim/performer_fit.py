"""Performer calibration by fitting the body model to the cloud: bone lengths from one A-pose.

The performer stands in an A-pose (arms out and down, the pose of Anny's rest mesh), facing the
sensor; `fit_apose` finds the Anny shape parameters (`sim.mesh_body`), the heading and the
horizontal position whose bare rest mesh best explains the points: every return near the mesh's
surface, and every mesh vertex the sensor faces near a return (a two-sided Chamfer fit with a
robust loss, scipy's least squares). The fitted body's skeleton is the performer's calibrated
skeleton (`FitResult.skeleton`, the Bandai joints of `sim.mesh_body`).

`stature_skeleton` is the estimate without a pose to hold: the skeleton of the population's
average build at a stature (read from the cloud's top, e.g. over the first second of a take).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.skeleton import Skeleton
from sim.mesh_body import SHAPE_LABELS, Phenotype, build_mesh_body, load_basis, with_stature


@dataclass(frozen=True)
class FitResult:
    phenotype: Phenotype
    skeleton: Skeleton
    yaw_deg: float
    position: tuple[float, float]
    rms_m: float  # RMS distance of the returns to the fitted surface
    evaluations: int


def _posed_rest(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    basis = load_basis()
    v, j = basis.rest(np.clip(params, 0.0, 1.0))
    shift = np.array([-j[1, 0], -v[:, 1].min(), -j[1, 2]])
    return v + shift, j + shift


def fit_apose(points: np.ndarray, sensor_position: np.ndarray, *, floor_y: float = 0.0, max_points: int = 600,
              seed: int = 0) -> FitResult:
    """Fit the body to one A-pose frame: points (N, 3) world (y up) on the performer, the sensor's
    world position (3,). Returns the fitted phenotype and its skeleton."""
    import open3d as o3d
    from scipy.optimize import least_squares
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 50 or not np.all(np.isfinite(pts)):
        raise ValueError(f"fit_apose needs at least 50 finite points (N, 3), got {pts.shape}")
    rng = np.random.default_rng(seed)
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    pts = pts - np.array([0.0, floor_y, 0.0])
    sensor = np.asarray(sensor_position, dtype=np.float64) - np.array([0.0, floor_y, 0.0])
    tree = cKDTree(pts)
    tri = load_basis().triangles
    centre = pts.mean(axis=0)
    to_sensor = sensor - centre
    facing = np.degrees(np.arctan2(to_sensor[0], to_sensor[2]))  # the body's +z towards the sensor
    top = np.percentile(pts[:, 1], 99.5)
    n_eval = [0]

    def place(params):
        v, j = _posed_rest(params[:6])
        yaw = np.radians(params[6])
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        off = np.array([params[7], 0.0, params[8]])
        return v @ R.T + off, R

    def residuals(params):
        n_eval[0] += 1
        V, _ = place(params)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(tri.astype(np.uint32)))
        d_pts = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().astype(np.float64)
        # mesh vertices that face the sensor should have returns near them
        a, b, c = V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]]
        n = np.cross(b - a, c - a)
        front = np.einsum("ij,ij->i", a - sensor, n) < 0
        vis = np.zeros(len(V))
        vis[tri[front].ravel()] = 1.0
        d_v, _ = tree.query(V)
        # a fixed-length residual: the vertices turned away count zero (the robust loss forgives
        # the few the sensor misses between its beams)
        return np.concatenate([d_pts, np.sqrt(len(pts) / len(V)) * 0.5 * vis * d_v])

    best = None
    for yaw0 in (facing, facing + 25.0, facing - 25.0):
        x0 = np.array([0.5] * 6 + [yaw0, centre[0], centre[2]])
        # start from the stature the cloud shows (the top of the head is above every return)
        try:
            x0[SHAPE_LABELS.index("height")] = with_stature(Phenotype(), float(np.clip(top + 0.01, 1.2, 2.2))).height
        except ValueError:
            pass
        lo = np.array([0.0] * 6 + [yaw0 - 60, centre[0] - 0.5, centre[2] - 0.5])
        hi = np.array([1.0] * 6 + [yaw0 + 60, centre[0] + 0.5, centre[2] + 0.5])
        res = least_squares(residuals, x0, bounds=(lo, hi), loss="soft_l1", f_scale=0.02,
                            diff_step=np.array([1e-2] * 6 + [1e-2, 1e-3, 1e-3]), max_nfev=60)
        if best is None or res.cost < best.cost:
            best = res
    params = best.x
    shape = dict(zip(SHAPE_LABELS, (float(np.clip(v, 0, 1)) for v in params[:6]), strict=True))
    phen = Phenotype(**shape, hair=0.0)
    body = build_mesh_body(phen)
    d = residuals(params)[: len(pts)]
    return FitResult(phen, body.skeleton, float(params[6]), (float(params[7]), float(params[8])),
                     float(np.sqrt(np.mean(d**2))), n_eval[0])


# The highest return of a walking performer is this far below the top of the head (median over
# the first second of the bundled walk, six bodies of the training draw, ML-X at 3 m:
# scripts/measure_calibration.py prints it).
STATURE_TOP_BIAS = 0.033


def stature_from_tops(tops: list[float]) -> float:
    """The performer's stature (m) from the highest return above the floor of each frame."""
    return float(np.median(tops)) + STATURE_TOP_BIAS


def simulate_apose(body, rng: np.random.Generator, *, distance: float = 4.0, height: float = 1.0):
    """One ML-X frame of a mesh body holding the A-pose (its rest pose), facing the sensor from
    `distance`, the sensor level: (the returns on the body (N, 3) world, the sensor's world position
    (3,)). 4 m: at 3 m the ML-X's 35 degrees of view end at 1.9 m (sensor 1 m high, level) and a
    tall performer's head is cut off, which costs the fit (3.9 % vs 2.1 % on a 1.97 m body)."""
    from model.sensor import SensorSpec
    from sim.lidar import LidarNoise, Mount, VirtualLidarSensor
    from sim.room import floor_only

    mount = Mount((0.0, height, distance), yaw_deg=180.0, pitch_deg=0.0)
    sensor = VirtualLidarSensor(SensorSpec(), mount, floor_only((0.0, 0.0), 0.0).mesh(), body,
                                LidarNoise(0.015, 0.01))
    scan = sensor.scan(body.rest_pose(), rng)
    T = mount.T_world_sensor()
    return scan.points[scan.foreground].astype(np.float64) @ T[:3, :3].T + T[:3, 3], np.asarray(mount.position)


def stature_skeleton(stature_m: float) -> Skeleton:
    """The skeleton of the population's average build (`Phenotype()` but for height) at a stature."""
    return build_mesh_body(with_stature(Phenotype(hair=0.0), float(stature_m))).skeleton


def bone_length_error_pct(estimate: Skeleton, truth: Skeleton) -> float:
    """Mean over the bones (every joint but the root and the pelvis) of |length error| / true length, %."""
    le = np.linalg.norm(estimate.offsets[2:], axis=1)
    lt = np.linalg.norm(truth.offsets[2:], axis=1)
    return float(np.mean(np.abs(le - lt) / lt) * 100)
