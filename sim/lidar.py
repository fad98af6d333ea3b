"""The virtual solid-state LiDAR: the paper's beam grid cast into a room with a moving body.

Rays are exactly `SensorSpec.beam_directions()` (so `SensorSpec.beam_index` recovers each
return's beam from its direction), rotated into the world by the mount. The room is static and
so is the sensor, so the room's range image is cast once, when the LiDAR is made; each frame only
casts the beams whose directions fall in the body's angular bounding box, against a scene of the
posed body built for that frame, and keeps the nearer of body and room. Measured (see
`sim.bench`): rebuilding a ~2,000-triangle body scene and casting ~1,000 rays costs about 0.5 ms
on one core, well under casting all 10,752 beams into the room every frame.

Returns are ranges along the beam with Gaussian noise, beam dropout (a return lost with a fixed
probability), and the sensor's minimum and maximum range. Points are in the sensor frame (x
forward, y left, z up, ROS REP 103).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
import open3d as o3d

from model.sensor import SensorSpec
from sim.body import BodyMesh

o3c = o3d.core


@dataclass(frozen=True)
class Mount:
    """Where the sensor sits in the world (y up): position (3,) metres; yaw, pitch, roll degrees.

    yaw: the heading of the sensor's forward (x) axis about world +y, 0 = looking along +z, 90 =
    along +x. pitch: forward axis tilted up (positive) or down. roll: about the forward axis,
    positive turns the sensor's left (y) axis up.
    """

    position: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Mount.position must be 3 finite numbers, got {self.position!r}")
        for name in ("yaw_deg", "pitch_deg", "roll_deg"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"Mount.{name} must be finite, got {v!r}")
        if abs(self.pitch_deg) > 89:
            raise ValueError(f"Mount.pitch_deg must be within ±89°, got {self.pitch_deg}")

    def rotation(self) -> np.ndarray:
        """R_world_sensor (3, 3): its columns are the sensor's x, y, z axes in the world."""
        yaw, pitch, roll = np.radians([self.yaw_deg, self.pitch_deg, self.roll_deg])
        fwd = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        up = np.array([0.0, 1.0, 0.0])
        base = np.stack([fwd, np.cross(up, fwd), up], axis=1)  # level sensor: x fwd, y left, z up
        cp, sp = np.cos(pitch), np.sin(pitch)
        cr, sr = np.cos(roll), np.sin(roll)
        R_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])  # about sensor y, x -> up
        R_roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])  # about sensor x
        return base @ R_pitch @ R_roll

    def T_world_sensor(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation()
        T[:3, 3] = self.position
        return T

    def to_json(self) -> str:
        return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()})


@dataclass(frozen=True)
class Scan:
    """One frame's returns: points (P, 3) float32 sensor frame, foreground (P,) bool, beam_index (P,) int32."""

    points: np.ndarray
    foreground: np.ndarray
    beam_index: np.ndarray


@dataclass(frozen=True)
class LidarNoise:
    """range_std: Gaussian range noise (m); dropout: probability that any return is lost;
    body_dropout: further probability that a return from the body is lost (a dark, matte suit
    such as the black mocap suits of the paper's capture returns less light than walls do)."""

    range_std: float = 0.015
    dropout: float = 0.01
    body_dropout: float = 0.0
    range_std_quadratic: float = 0.0  # m per m^2: depth cameras' error grows as range^2

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range_std) and 0 <= self.range_std <= 0.5):
            raise ValueError(f"range_std must be in [0, 0.5] m, got {self.range_std!r}")
        if not (np.isfinite(self.dropout) and 0 <= self.dropout < 1):
            raise ValueError(f"dropout must be a probability in [0, 1), got {self.dropout!r}")
        if not (np.isfinite(self.body_dropout) and 0 <= self.body_dropout < 1):
            raise ValueError(f"body_dropout must be a probability in [0, 1), got {self.body_dropout!r}")
        if not (np.isfinite(self.range_std_quadratic) and 0 <= self.range_std_quadratic <= 0.1):
            raise ValueError(f"range_std_quadratic must be in [0, 0.1] m/m^2, got {self.range_std_quadratic!r}")


def _scene(vertices: np.ndarray, triangles: np.ndarray, nthreads: int = 1):
    scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
    triangles = o3c.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32))
    scene.add_triangles(o3c.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)), triangles)
    return scene


def facing_triangles(g_vertices: np.ndarray, triangles: np.ndarray, origin: np.ndarray,
                     two_sided: np.ndarray | None = None) -> np.ndarray:
    """The triangles (K, 3) of an outward-oriented surface that face a viewpoint, plus the
    `two_sided` ones (T,) bool (open cloth, seen from both sides).

    A ray from `origin` first meets a closed outward surface on a triangle facing it, so casting
    against these alone gives the same first hits; Open3D builds its BVH at the first cast, in
    time linear in the triangles, so halving them halves the largest cost of a skinned frame.
    Whether a triangle faces the origin is the same at every point of its plane: (v0 - o) . n < 0."""
    x, y, z = (np.ascontiguousarray(g_vertices[:, k] - origin[k]) for k in range(3))
    i, j, k = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    xa, ya, za, xb, yb, zb, xc, yc, zc = x[i], y[i], z[i], x[j], y[j], z[j], x[k], y[k], z[k]
    # (a - o) . ((b - a) x (c - a)) is the triple product of a - o, b - o, c - o
    det = xa * (yb * zc - zb * yc) - ya * (xb * zc - zb * xc) + za * (xb * yc - yb * xc)
    front = det < 0
    if two_sided is not None:
        front |= two_sided
    return triangles[front]


def _t_hit(scene, rays: np.ndarray, nthreads: int) -> np.ndarray:
    """First-hit distance per ray (float32, inf: none), copied out of Open3D's memory.

    No Open3D tensor outlives the call: Open3D's memory statistics count tensors still alive at
    interpreter exit as leaks and then end the process with exit status 1 (seen in CI after a
    passing test run), so nothing here keeps a view into Open3D-owned buffers.
    """
    hits = scene.cast_rays(o3c.Tensor(np.ascontiguousarray(rays, dtype=np.float32)), nthreads=nthreads)
    return hits["t_hit"].numpy().copy()


def _instanced_scene(body: BodyMesh, far: float, nthreads: int):
    """(part shifts (P, 3), scene) of the body's parts laid out once, each rigid in its bone's frame.

    Part p's local mesh is shifted to its own cell of a 3D grid around the origin (small
    coordinates keep float32 precise). A ray moved into part p's frame starts within `far` of that
    part (farther parts are skipped), so with cells 2 * far + 2 m apart any hit on another part's
    copy is beyond `far`: discarded.
    """
    spacing = 2.0 * far + 2.0
    n_parts = len(body.part_bone)
    side = int(np.ceil(n_parts ** (1 / 3)))
    cells = np.stack(np.unravel_index(np.arange(n_parts), (side,) * 3), axis=1) - (side - 1) / 2
    shift = cells * spacing  # (P, 3)
    part_of_vertex = np.repeat(np.arange(n_parts), np.diff(body.part_vertices))
    tris = np.ascontiguousarray(body.triangles, dtype=np.uint32)
    return shift, _scene(body.l_vertices + shift[part_of_vertex], tris, nthreads)


METHODS = ("instanced", "rebuild")


def kept_returns(t: np.ndarray, fg: np.ndarray, min_range: float, max_range: float, noise, rng: np.random.Generator
                 ) -> np.ndarray:
    """Indices of the rays that return: in range, then beam dropout, then the body's own dropout
    (the draws in that order, so a session is reproducible from its seed)."""
    valid = (t >= min_range) & (t <= max_range)
    if noise.dropout > 0:
        valid &= rng.random(len(t)) >= noise.dropout
    if noise.body_dropout > 0:
        valid &= ~fg | (rng.random(len(t)) >= noise.body_dropout)
    return np.flatnonzero(valid)


class VirtualLidarSensor:
    """A mounted sensor in a static room; `scan(pose, rng)` gives one frame.

    spec: the beam grid; mount: the pose; room_mesh: (vertices (V, 3), triangles (T, 3)) world, or
    None; body: the performer's `BodyMesh` (rigid parts) or `sim.mesh_body.MeshBody` (a skinned
    mesh: always cast by "rebuild", against its triangles that face the sensor), or None (the
    room only).

    method "instanced" (default, fastest): every body part is rigid in its bone's frame, so the
    parts sit once in a static scene, each at its own far-apart place, and each frame casts the
    beams of each part's angular box, moved into that part's frame, in one call: no scene is
    built per frame. "rebuild": pose the mesh and build a scene of it every frame (the simple,
    obviously correct reference; both give the same hits).
    """

    def __init__(
        self,
        spec: SensorSpec,
        mount: Mount,
        room_mesh: tuple[np.ndarray, np.ndarray] | None,
        body: BodyMesh | None = None,
        noise: LidarNoise = LidarNoise(),
        *,
        method: str = "instanced",
        nthreads: int = 1,
    ):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.spec = spec
        self.mount = mount
        self.noise = noise
        self.method = method
        self.nthreads = nthreads
        self.body = body
        self.R = mount.rotation()  # (3, 3) world <- sensor
        self.origin = np.asarray(mount.position, dtype=np.float64)
        self.s_dirs = spec.beam_directions()  # (N, 3) sensor frame
        self.g_dirs = self.s_dirs @ self.R.T  # (N, 3) world
        self._rays = np.concatenate(
            [np.broadcast_to(self.origin, self.g_dirs.shape), self.g_dirs], axis=1
        ).astype(np.float32)  # (N, 6)
        self._s_dirs32 = self.s_dirs.astype(np.float32)
        self.room_range = np.full(spec.n_beams, np.inf, dtype=np.float32)
        if room_mesh is not None and len(room_mesh[1]):
            scene = _scene(room_mesh[0], room_mesh[1], nthreads)
            self.room_range = _t_hit(scene, self._rays, nthreads)
        self._half_h = np.radians(spec.h_fov_deg) / 2
        self._half_v = np.radians(spec.v_fov_deg) / 2
        if body is not None:
            self._body_tris = np.ascontiguousarray(body.triangles, dtype=np.uint32)
            self._far = spec.max_range + 2.0
            if getattr(body, "deforms", False):  # a skinned mesh has no rigid parts to instance
                self.method = "rebuild"
            else:
                self._part_shift, self._instanced = _instanced_scene(body, self._far, nthreads)

    # -- angular boxes -------------------------------------------------------------------------

    def _grid_coords(self, g_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Fractional (col, row) (V,) of world points in the beam grid; False if any is beside/behind."""
        s_v = (g_points - self.origin) @ self.R  # (V, 3) sensor frame
        x = s_v[:, 0]
        if len(x) and np.min(x) < 0.05:
            return np.empty(0), np.empty(0), False
        az = np.arctan2(s_v[:, 1], x)
        el = np.arctan2(s_v[:, 2], np.hypot(x, s_v[:, 1]))
        col_f = (az / (2 * self._half_h) + 0.5) * self.spec.cols
        row_f = (0.5 - el / (2 * self._half_v)) * self.spec.rows
        return col_f, row_f, True

    def _box_beams(self, cmin: float, cmax: float, rmin: float, rmax: float) -> np.ndarray:
        """Beams whose centres may fall in a fractional (col, row) box, one beam of margin."""
        spec = self.spec
        c0, c1 = max(int(np.floor(cmin - 0.5)), 0), min(int(np.ceil(cmax + 0.5)), spec.cols)
        r0, r1 = max(int(np.floor(rmin - 0.5)), 0), min(int(np.ceil(rmax + 0.5)), spec.rows)
        if c0 >= c1 or r0 >= r1:
            return np.zeros(0, dtype=np.int64)
        return (np.arange(r0, r1)[:, None] * spec.cols + np.arange(c0, c1)[None, :]).ravel()

    def _boxes_beams(self, cmin, cmax, rmin, rmax, keep) -> tuple[np.ndarray, np.ndarray]:
        """`_box_beams` for P boxes at once (P,) each: beams (M,) and the box (M,) of each."""
        spec = self.spec
        c0 = np.clip(np.floor(cmin - 0.5), 0, spec.cols).astype(np.int64)
        c1 = np.clip(np.ceil(cmax + 0.5), 0, spec.cols).astype(np.int64)
        r0 = np.clip(np.floor(rmin - 0.5), 0, spec.rows).astype(np.int64)
        r1 = np.clip(np.ceil(rmax + 0.5), 0, spec.rows).astype(np.int64)
        w = np.maximum(c1 - c0, 0)
        n = np.where(keep, w * np.maximum(r1 - r0, 0), 0)  # (P,) beams per box
        box = np.repeat(np.arange(len(n)), n)  # (M,)
        i = np.arange(len(box)) - np.repeat(np.cumsum(n) - n, n)  # index within its box
        wb = w[box]
        beams = (r0[box] + i // np.maximum(wb, 1)) * spec.cols + c0[box] + i % np.maximum(wb, 1)
        return beams, box

    def body_beams(self, g_vertices: np.ndarray) -> np.ndarray:
        """Indices (M,) of the beams that may hit a body with these world vertices (V, 3)."""
        col_f, row_f, ok = self._grid_coords(g_vertices)
        if not ok:  # beside or behind the sensor: angles wrap; cast everything
            return np.arange(self.spec.n_beams)
        return self._box_beams(col_f.min(), col_f.max(), row_f.min(), row_f.max())

    # -- casting -------------------------------------------------------------------------------

    def _body_rebuild(self, g_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        beams = self.body_beams(g_vertices)
        if not len(beams):
            return beams, np.zeros(0, dtype=np.float32)
        tris = self._body_tris
        if getattr(self.body, "deforms", False):
            tris = facing_triangles(g_vertices, tris, self.origin, self.body.two_sided)
        scene = _scene(g_vertices, tris, self.nthreads)
        return beams, _t_hit(scene, self._rays[beams], self.nthreads)

    def _body_instanced(self, g_positions, g_rotm, g_vertices) -> tuple[np.ndarray, np.ndarray]:
        body = self.body
        col_f, row_f, ok = self._grid_coords(g_vertices)
        if not ok:
            return self._body_rebuild(g_vertices)
        starts = body.part_vertices[:-1]
        cmin, cmax = np.minimum.reduceat(col_f, starts), np.maximum.reduceat(col_f, starts)
        rmin, rmax = np.minimum.reduceat(row_f, starts), np.maximum.reduceat(row_f, starts)
        bone_pos = g_positions[body.part_bone]  # (P, 3)
        near = np.linalg.norm(bone_pos - self.origin, axis=1) < self._far - 1.0
        beams, parts = self._boxes_beams(cmin, cmax, rmin, rmax, near)
        if not len(beams):
            return beams, np.zeros(0, dtype=np.float32)
        R_part = g_rotm[body.part_bone]  # (P, 3, 3) world <- bone
        o_local = np.einsum("pji,pj->pi", R_part, self.origin - bone_pos) + self._part_shift  # (P, 3)
        d_local = np.einsum("mji,mj->mi", R_part[parts], self.g_dirs[beams])  # (M, 3) R^T d
        rays = np.concatenate([o_local[parts], d_local], axis=1).astype(np.float32)  # (M, 6)
        t = _t_hit(self._instanced, rays, self.nthreads)
        t = np.where(t < self._far, t, np.inf).astype(np.float32)
        # nearest hit over the parts of each beam
        t_beam = np.full(self.spec.n_beams, np.inf, dtype=np.float32)
        np.minimum.at(t_beam, beams, t)
        hit = np.flatnonzero(np.isfinite(t_beam))
        return hit, t_beam[hit]

    def true_ranges(self, pose: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free first-hit range per beam (N,) float32 (inf: no hit) and body-hit flag (N,).

        pose: (g_positions (J, 3), g_rotm (J, 3, 3)) of the body, or None for the empty room.
        """
        t = self.room_range.copy()
        fg = np.zeros(self.spec.n_beams, dtype=bool)
        if pose is None:
            return t, fg
        if self.body is None:
            raise ValueError("this sensor was made without a body; pass body= to cast one")
        g_positions, g_rotm = pose
        g_vertices = self.body.pose(g_positions, g_rotm)
        if self.method == "rebuild":
            beams, t_body = self._body_rebuild(g_vertices)
        else:
            beams, t_body = self._body_instanced(g_positions, g_rotm, g_vertices)
        hit = t_body < t[beams]
        t[beams[hit]] = t_body[hit]
        fg[beams[hit]] = True
        return t, fg

    def scan(self, pose: tuple[np.ndarray, np.ndarray] | None, rng: np.random.Generator, frame: int = 0) -> Scan:
        """One frame: the body at `pose` (see `true_ranges`), or None for the empty room.

        frame: the session frame (the grid is the same in every frame, so it is not used)."""
        t, fg = self.true_ranges(pose)
        beams = kept_returns(t, fg, self.spec.min_range, self.spec.max_range, self.noise, rng)
        r = t[beams]
        if self.noise.range_std > 0:
            r += np.float32(self.noise.range_std) * rng.standard_normal(len(r), dtype=np.float32)
        points = np.take(self._s_dirs32, beams, axis=0)  # (P, 3) sensor frame
        points *= r[:, None]
        return Scan(points, fg[beams], beams.astype(np.int32))


class ProfileLidarSensor:
    """A mounted sensor of any scan pattern (`formats.profiles.SensorProfile`) in a static room.

    The same contract as `VirtualLidarSensor` (`scan(pose, rng, frame)` gives one frame's
    returns), for patterns that are not the ML-X grid: spinning rings, depth-camera pixels, and
    time-varying patterns whose rays differ every frame (`profile.time_varying`: the room is
    then cast every frame too; otherwise once, here).

    Which rays may hit the body is decided per body part with a cone: the part's bounding sphere
    seen from the sensor, plus a margin, so it works at any azimuth (360-degree sensors have no
    grid to box and wrap around behind). Those rays are cast in the parts' frames against one
    static instanced scene, as `VirtualLidarSensor`'s "instanced" method does.
    """

    CONE_MARGIN = np.radians(0.5)

    def __init__(self, profile, mount: Mount, room_mesh: tuple[np.ndarray, np.ndarray] | None,
                 body: BodyMesh | None = None, noise: LidarNoise = LidarNoise(), *, nthreads: int = 1):
        self.profile = profile
        self.spec = profile.spec()
        self.mount = mount
        self.noise = noise
        self.nthreads = nthreads
        self.body = body
        self.R = mount.rotation()  # (3, 3) world <- sensor
        self.origin = np.asarray(mount.position, dtype=np.float64)
        self._room = None
        if room_mesh is not None and len(room_mesh[1]):
            self._room = _scene(room_mesh[0], room_mesh[1], nthreads)
        self._fixed = None if profile.time_varying else self._rays_of(0)
        if body is not None:
            self._far = min(profile.max_range, 30.0) + 2.0  # a body farther than 30 m is not seen
            if getattr(body, "deforms", False):
                self._body_tris = np.ascontiguousarray(body.triangles, dtype=np.uint32)
            else:
                self._part_shift, self._instanced = _instanced_scene(body, self._far, nthreads)

    def _rays_of(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s_dirs (N, 3) float32, g_dirs (N, 3) float64, room range (N,) float32) of a frame."""
        s_dirs = self.profile.directions(frame)
        g_dirs = s_dirs @ self.R.T
        room = np.full(len(s_dirs), np.inf, dtype=np.float32)
        if self._room is not None:
            rays = np.concatenate([np.broadcast_to(self.origin, g_dirs.shape), g_dirs], axis=1)
            room = _t_hit(self._room, rays, self.nthreads)
        return s_dirs.astype(np.float32), g_dirs, room

    def rays(self, frame: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._fixed if self._fixed is not None else self._rays_of(frame)

    def _body_hits(self, g_dirs: np.ndarray, g_positions, g_rotm) -> tuple[np.ndarray, np.ndarray]:
        """(rays (M,) that hit the body, their range (M,)) for world ray directions (N, 3)."""
        body = self.body
        g_vertices = body.pose(g_positions, g_rotm)  # (V, 3)
        if getattr(body, "deforms", False):
            return self._skinned_hits(g_dirs, g_vertices)
        starts = body.part_vertices[:-1]
        lo, hi = np.minimum.reduceat(g_vertices, starts), np.maximum.reduceat(g_vertices, starts)
        centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo, axis=1)  # (P, 3), (P,)
        to_part = centre - self.origin
        dist = np.linalg.norm(to_part, axis=1)
        inside = dist <= radius + 1e-3  # the sensor is inside this part's sphere: every ray
        half = np.where(inside, np.pi, np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0)))
        cos_lim = np.cos(np.minimum(half + self.CONE_MARGIN, np.pi))  # (P,)
        u = to_part / np.maximum(dist, 1e-9)[:, None]
        keep = dist - radius < self._far - 1.0
        # The whole body's cone first (cheap), then each part's among those rays.
        b_lo, b_hi = lo.min(axis=0), hi.max(axis=0)
        b_c, b_r = 0.5 * (b_lo + b_hi), 0.5 * float(np.linalg.norm(b_hi - b_lo))
        b_d = float(np.linalg.norm(b_c - self.origin))
        if b_d > b_r + 1e-3:
            b_cos = np.cos(min(np.arcsin(b_r / b_d) + self.CONE_MARGIN, np.pi))
            cand = np.flatnonzero(g_dirs @ ((b_c - self.origin) / b_d) >= b_cos)
        else:
            cand = np.arange(len(g_dirs))
        if not len(cand) or not keep.any():
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        parts_kept = np.flatnonzero(keep)
        hit_mask = (g_dirs[cand] @ u[parts_kept].T) >= cos_lim[parts_kept][None, :]  # (M0, P')
        ray_i, part_j = np.nonzero(hit_mask)
        beams, parts = cand[ray_i], parts_kept[part_j]
        if not len(beams):
            return beams, np.zeros(0, dtype=np.float32)
        bone_pos = g_positions[body.part_bone]  # (P, 3)
        R_part = g_rotm[body.part_bone]  # (P, 3, 3) world <- bone
        o_local = np.einsum("pji,pj->pi", R_part, self.origin - bone_pos) + self._part_shift  # (P, 3)
        d_local = np.einsum("mji,mj->mi", R_part[parts], g_dirs[beams])  # (M, 3)
        rays = np.concatenate([o_local[parts], d_local], axis=1).astype(np.float32)  # (M, 6)
        t = _t_hit(self._instanced, rays, self.nthreads)
        t = np.where(t < self._far, t, np.inf).astype(np.float32)
        t_beam = np.full(len(g_dirs), np.inf, dtype=np.float32)
        np.minimum.at(t_beam, beams, t)
        hit = np.flatnonzero(np.isfinite(t_beam))
        return hit, t_beam[hit]

    def _skinned_hits(self, g_dirs: np.ndarray, g_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_body_hits` for a skinned mesh: the rays in the whole body's cone, cast against a
        scene of this frame's posed mesh."""
        lo, hi = g_vertices.min(axis=0), g_vertices.max(axis=0)
        c, r = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
        d = float(np.linalg.norm(c - self.origin))
        if d - r > self._far - 1.0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        if d > r + 1e-3:
            cos_lim = np.cos(min(np.arcsin(r / d) + self.CONE_MARGIN, np.pi))
            cand = np.flatnonzero(g_dirs @ ((c - self.origin) / d) >= cos_lim)
        else:
            cand = np.arange(len(g_dirs))
        if not len(cand):
            return cand, np.zeros(0, dtype=np.float32)
        scene = _scene(g_vertices, facing_triangles(g_vertices, self._body_tris, self.origin, self.body.two_sided),
                       self.nthreads)
        rays = np.concatenate([np.broadcast_to(self.origin, (len(cand), 3)), g_dirs[cand]], axis=1)
        t = _t_hit(scene, rays, self.nthreads)
        hit = np.isfinite(t)
        return cand[hit], t[hit]

    def true_ranges(self, pose, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free first-hit range per ray (N,) float32 (inf: none) and body-hit flag (N,)."""
        _, g_dirs, room = self.rays(frame)
        t = room.copy()
        fg = np.zeros(len(t), dtype=bool)
        if pose is None:
            return t, fg
        if self.body is None:
            raise ValueError("this sensor was made without a body; pass body= to cast one")
        beams, t_body = self._body_hits(g_dirs, *pose)
        nearer = t_body < t[beams]
        t[beams[nearer]] = t_body[nearer]
        fg[beams[nearer]] = True
        return t, fg

    def scan(self, pose, rng: np.random.Generator, frame: int = 0) -> Scan:
        """Frame `frame` of the session: the body at `pose`, or None for the empty room."""
        s_dirs = self.rays(frame)[0]
        t, fg = self.true_ranges(pose, frame)
        beams = kept_returns(t, fg, self.profile.min_range, self.profile.max_range, self.noise, rng)
        r = t[beams]
        std = self.noise.range_std + self.noise.range_std_quadratic * np.square(r)
        if np.any(std > 0):
            r = r + (std * rng.standard_normal(len(r))).astype(np.float32)
        points = np.take(s_dirs, beams, axis=0)  # (P, 3) sensor frame
        points *= r[:, None]
        return Scan(points, fg[beams], beams.astype(np.int32))


def make_sensor(profile, mount: Mount, room_mesh, body: BodyMesh | None = None, noise: LidarNoise = LidarNoise(),
                *, method: str = "instanced", nthreads: int = 1):
    """The simulated sensor of a profile: the ML-X grid's own caster for ``grid`` profiles (the
    sessions it always made), `ProfileLidarSensor` for every other pattern."""
    if profile.pattern == "grid":
        return VirtualLidarSensor(profile.spec(), mount, room_mesh, body, noise, method=method, nthreads=nthreads)
    return ProfileLidarSensor(profile, mount, room_mesh, body, noise, nthreads=nthreads)
