"""Synthetic LiDAR scenes with a known floor and a known foreground, for tests and the benchmark.

A tiny ray caster: the sensor's beam grid (``model.sensor.SensorSpec``) is cast into a world made of
a floor (y = 0), walls, axis-aligned boxes (furniture) and people built from ellipsoids. It is not
the simulator (``sim/``): no body model, no motion capture, just enough geometry to check the
calibration maths against exact answers without a dataset.

World frame as calibrated (+y up, floor y = 0, sensor at (0, height, 0) looking along +z when pitch is
zero). Sensor frame x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.sensor import SensorSpec


def sensor_rotation(pitch: float, roll: float, yaw: float = 0.0) -> np.ndarray:
    """R_world_sensor (3, 3): roll about the sensor's forward axis, then pitch (positive nose up),
    then yaw about world up."""
    # Columns: the sensor's x (forward), y (left), z (up) in the world, level sensor facing +z.
    base = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # Rotation about the sensor's y (left) axis by -pitch raises the forward axis.
    r_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    r_roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    r_yaw = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return r_yaw @ base @ r_pitch @ r_roll


def sensor_transform(height: float, pitch: float, roll: float, yaw: float = 0.0) -> np.ndarray:
    """T_world_sensor (4, 4) of a sensor ``height`` metres above the floor origin."""
    T = np.eye(4)
    T[:3, :3] = sensor_rotation(pitch, roll, yaw)
    T[:3, 3] = (0.0, height, 0.0)
    return T


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


@dataclass(frozen=True)
class Ellipsoid:
    centre: tuple[float, float, float]
    radii: tuple[float, float, float]


def person(x: float, z: float, *, height: float = 1.75, phase: float = 0.0, arms_out: float = 0.0):
    """A standing/walking person (list of ``Ellipsoid``) with feet on the floor at (x, z).

    ``phase`` swings the legs and arms (walking), ``arms_out`` (0..1) raises the arms sideways.
    Body axes are world axes (the person faces -z, towards a sensor at the origin).
    """
    s = height / 1.75
    swing = 0.25 * np.sin(phase)
    parts = [
        ((0.0, 1.62, 0.0), (0.10, 0.12, 0.11)),  # head
        ((0.0, 1.22, 0.0), (0.19, 0.30, 0.12)),  # torso
        ((0.0, 0.90, 0.0), (0.17, 0.12, 0.11)),  # hips
        ((-0.10, 0.68, swing * 0.5), (0.08, 0.22, 0.08)),  # thighs
        ((0.10, 0.68, -swing * 0.5), (0.08, 0.22, 0.08)),
        ((-0.10, 0.27, swing), (0.06, 0.24, 0.06)),  # shins
        ((0.10, 0.27, -swing), (0.06, 0.24, 0.06)),
        ((-0.10, 0.035, swing - 0.04), (0.05, 0.035, 0.12)),  # feet
        ((0.10, 0.035, -swing - 0.04), (0.05, 0.035, 0.12)),
    ]
    # Each arm a chain of spheres from the shoulder, raised by arms_out * 90°, swinging when walking.
    angle = 0.5 * np.pi * arms_out
    for side in (-1.0, 1.0):
        direction = np.array([side * np.sin(angle), -np.cos(angle), -side * swing * 0.5])
        direction /= np.linalg.norm(direction)
        shoulder = np.array([side * 0.21, 1.42, 0.0])
        for k in range(6):
            centre = shoulder + (0.04 + 0.11 * k) * direction
            parts.append((tuple(centre), (0.05, 0.05, 0.05)))
    return [
        Ellipsoid((x + s * cx, s * cy, z + s * cz), (s * rx, s * ry, s * rz))
        for (cx, cy, cz), (rx, ry, rz) in parts
    ]


@dataclass(frozen=True)
class Room:
    """A rectangular room: x in [-half_width, half_width], z in [-back, depth], floor y = 0."""

    half_width: float = 4.0
    depth: float = 7.0
    back: float = 1.0
    ceiling: float | None = 2.8
    floor: bool = True
    furniture: tuple[Box, ...] = field(default_factory=tuple)
    props: tuple[Ellipsoid, ...] = field(default_factory=tuple)


def _ray_plane(g_origin, g_dirs, axis: int, value: float) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (value - g_origin[axis]) / g_dirs[:, axis]
    return np.where(t > 1e-6, t, np.inf)


def _ray_box(g_origin, g_dirs, box: Box) -> np.ndarray:
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - g_origin) / g_dirs
        t2 = (hi - g_origin) / g_dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    return np.where(hit, t_near, np.inf)


def _ray_ellipsoid(g_origin, g_dirs, e: Ellipsoid) -> np.ndarray:
    radii = np.asarray(e.radii)
    o = (g_origin - np.asarray(e.centre)) / radii
    d = g_dirs / radii
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * d @ o
    c = o @ o - 1.0
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


class ProfileFrame:
    """One frame of a scan pattern (a ``formats.profiles.SensorProfile``, any pattern) as the sensor
    ``render`` casts: its rays for that frame and its range limits."""

    def __init__(self, profile, frame: int):
        self.profile, self.frame = profile, frame
        self.min_range, self.max_range = profile.min_range, profile.max_range

    def beam_directions(self) -> np.ndarray:
        return self.profile.directions(self.frame)


def render(
    spec: SensorSpec,
    T_world_sensor: np.ndarray,
    room: Room,
    people=(),
    *,
    range_noise: float = 0.01,
    dropout: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cast every beam. Returns (s_points (N, 3) sensor frame, foreground (N,) bool: hit a person).

    ``people`` is a list of people (each a list of ``Ellipsoid``); beams with no hit within the
    sensor's range, and a ``dropout`` fraction of the others, give no return.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    s_dirs = spec.beam_directions()  # (B, 3)
    R, g_origin = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    g_dirs = s_dirs @ R.T  # (B, 3)
    hits = []
    if room.floor:
        hits.append(_ray_plane(g_origin, g_dirs, 1, 0.0))
    if room.ceiling is not None:
        hits.append(_ray_plane(g_origin, g_dirs, 1, room.ceiling))
    for axis, value in ((0, -room.half_width), (0, room.half_width), (2, room.depth), (2, -room.back)):
        hits.append(_ray_plane(g_origin, g_dirs, axis, value))
    hits += [_ray_box(g_origin, g_dirs, box) for box in room.furniture]
    hits += [_ray_ellipsoid(g_origin, g_dirs, e) for e in room.props]
    n_static = len(hits)
    for body in people:
        hits += [_ray_ellipsoid(g_origin, g_dirs, e) for e in body]
    t_all = np.stack(hits)  # (K, B)
    nearest = np.argmin(t_all, axis=0)
    t = t_all[nearest, np.arange(len(s_dirs))]
    t = t + rng.normal(0.0, range_noise, size=t.shape)
    keep = np.isfinite(t) & (t > spec.min_range) & (t < spec.max_range)
    if dropout > 0:
        keep &= rng.random(len(t)) >= dropout
    s_points = s_dirs[keep] * t[keep, None]
    return s_points.astype(np.float32), nearest[keep] >= n_static
