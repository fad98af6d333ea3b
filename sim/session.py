"""A simulated LiDAR session: a clip on a body, in a room, seen by a mounted virtual sensor.

`simulate_session` returns the arrays of a session file (`docs/session-format.md`); `Rig` is the
set-up they share with the live stream (`sim.live`). World coordinates are the clip's own
(metres, y up); the sensor is placed to frame the performer: at `distance` from the clip's mean
horizontal pelvis position, `sensor_height` above the floor, looking at it, pitched so the body
fills the vertical field of view.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from formats.profiles import SensorProfile, get_profile, grid_profile
from formats.session_file import SessionFile
from model.bvh import Motion, read_bvh
from model.rotations import matrix_from_quat
from model.sensor import SensorSpec
from model.skeleton import BANDAI_JOINTS
from sim.body import BodyMesh, BodyShape, body_motion, build_body, estimate_floor, fold_root, reference_pose
from sim.lidar import LidarNoise, Mount, Scan, make_sensor
from sim.mesh_body import MeshBody, Phenotype, body_from_spec, build_mesh_body, mesh_body_motion
from sim.room import Room, floor_only, random_room

# Foot contact rule (see docs/session-format.md): a foot is planted when its ankle or its toe is
# within CONTACT_HEIGHT of its standing height above the floor and that joint moves slower than
# CONTACT_SPEED.
CONTACT_HEIGHT = 0.05  # m
CONTACT_SPEED = 0.4  # m/s
MIN_CLEARANCE = 0.8  # m: the performer's pelvis never comes closer to the sensor than this (horizontally)
PERFORMER_REACH = 0.6  # m: the performer's area is the pelvis path grown by this


@dataclass(frozen=True)
class Placement:
    """How the sensor was placed: the mount, and the numbers it was derived from."""

    mount: Mount
    distance: float
    sensor_height: float
    heading_deg: float
    aim_xz: tuple[float, float]
    clearance: float

    def to_json(self) -> str:
        d = asdict(self)
        d["mount"] = json.loads(self.mount.to_json())
        return json.dumps(d)


def _check_number(name: str, value, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value!r}")
    return v


def load_motion(motion: Motion | str | Path, rate_hz: float) -> Motion:
    """A clip as a Motion at the sensor's rate, with the Bandai skeleton."""
    if isinstance(motion, (str, Path)):
        path = Path(motion)
        if not path.is_file():
            raise FileNotFoundError(f"no BVH clip at {str(path)!r}")
        motion = read_bvh(path)
    if not isinstance(motion, Motion):
        raise TypeError(f"motion must be a model.bvh.Motion or a BVH path, got {type(motion).__name__}")
    if tuple(motion.skeleton.names) != BANDAI_JOINTS:
        raise ValueError(
            f"the simulator needs the {len(BANDAI_JOINTS)}-joint Bandai Namco skeleton "
            f"({', '.join(BANDAI_JOINTS[:3])}, ...); this clip has joints {list(motion.skeleton.names)[:6]}..."
        )
    if motion.n_frames < 1:
        raise ValueError("the clip has no frames")
    if abs(motion.frame_time - 1.0 / rate_hz) > 1e-6:
        motion = motion.resample(rate_hz)
    return motion


def place_sensor(
    root_xz: np.ndarray,
    rng: np.random.Generator,
    *,
    distance: float,
    sensor_height: float,
    floor_y: float,
    body_top: float,
    heading_deg: float | None = None,
    pitch_deg: float | None = None,
    pitch_offset_deg: float = 0.0,
    roll_deg: float = 0.0,
    yaw_offset_deg: float = 0.0,
    spec: SensorSpec = SensorSpec(),
    min_clearance: float = MIN_CLEARANCE,
) -> Placement:
    """Aim at the mean pelvis position from `distance` away, `sensor_height` above the floor.

    root_xz (F, 2): the pelvis path (x, z). heading_deg: the direction the sensor looks (0 = +z);
    None draws one, retrying (64 tries) until the pelvis stays in front of the sensor, never
    within `min_clearance` of it, and inside the horizontal field of view (5° from its edges) in
    every frame; the best try otherwise. If the clearance still fails (a long walk straight at
    the sensor), the sensor backs off along its heading until it holds. pitch_deg None: centre
    the body (floor to `body_top`) vertically at the aim point.
    """
    aim = root_xz.mean(axis=0)
    half_fov = np.radians(spec.h_fov_deg / 2 - 5.0)  # the pelvis this far inside the edge of the view

    def clearance(h: float, d: float) -> float:
        fwd = np.array([np.sin(np.radians(h)), np.cos(np.radians(h))])
        pos = aim - d * fwd
        rel = root_xz - pos
        ahead = rel @ fwd  # the performer must stay in front of the sensor
        return float(np.min(np.where(ahead > 0, np.linalg.norm(rel, axis=1), -1.0)))

    def in_view(h: float, d: float) -> float:
        """Fraction of frames with the pelvis inside the horizontal field of view."""
        fwd = np.array([np.sin(np.radians(h)), np.cos(np.radians(h))])
        rel = root_xz - (aim - d * fwd)
        left = np.array([fwd[1], -fwd[0]])  # up x fwd in (x, z)
        az = np.arctan2(rel @ left, rel @ fwd)
        return float(np.mean(np.abs(az) < half_fov))

    if heading_deg is None:
        best_h, best_score = 0.0, (False, -1.0)
        for _ in range(64):
            h = float(rng.uniform(-180.0, 180.0))
            score = (clearance(h, distance) >= min_clearance, in_view(h, distance))
            if score > best_score:
                best_h, best_score = h, score
            if score == (True, 1.0):
                break
        heading = best_h
    else:
        heading = float(heading_deg)
    d = distance
    while clearance(heading, d) < min_clearance and d < spec.max_range:
        d += 0.25
    aim_dist = d
    if pitch_deg is None:
        low = np.degrees(np.arctan2(floor_y - (floor_y + sensor_height), aim_dist))
        high = np.degrees(np.arctan2(body_top - (floor_y + sensor_height), aim_dist))
        pitch = 0.5 * (low + high) + pitch_offset_deg
    else:
        pitch = float(pitch_deg)
    fwd = np.array([np.sin(np.radians(heading)), np.cos(np.radians(heading))])
    pos_xz = aim - d * fwd
    mount = Mount((float(pos_xz[0]), float(floor_y + sensor_height), float(pos_xz[1])),
                  yaw_deg=heading + yaw_offset_deg, pitch_deg=float(pitch), roll_deg=roll_deg)
    return Placement(mount, float(d), float(sensor_height), heading, (float(aim[0]), float(aim[1])),
                     clearance(heading, d))


class Rig:
    """Everything a simulated session needs, set up once: the ground truth, the body, the sensor.

    `scan(k, rng)` gives frame k of the session (k < empty_frames: the empty room).
    """

    def __init__(
        self,
        motion: Motion | str | Path,
        *,
        seed: int = 0,
        empty_frames: int = 0,
        body: str | BodyShape | Phenotype = "original",
        sensor_height: float = 1.0,
        distance: float = 3.0,
        heading_deg: float | None = None,
        pitch_deg: float | None = None,
        pitch_offset_deg: float = 0.0,
        roll_deg: float = 0.0,
        yaw_offset_deg: float = 0.0,
        noise_std: float | None = None,
        dropout: float | None = None,
        body_dropout: float = 0.0,
        room: str | Room = "random",
        floor_y: float | None = None,
        spec: SensorSpec | None = None,
        method: str = "instanced",
        profile: str | SensorProfile | None = None,
    ):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if isinstance(empty_frames, bool) or not isinstance(empty_frames, (int, np.integer)) or empty_frames < 0:
            raise ValueError(f"empty_frames must be a non-negative integer, got {empty_frames!r}")
        # The sensor: a named profile (formats.profiles), or the ML-X grid of `spec` (the default).
        if profile is not None and spec is not None:
            raise ValueError("give the sensor as profile= or as spec=, not both")
        self.profile = get_profile(profile) if profile is not None else grid_profile(spec or SensorSpec())
        spec = self.profile.spec()
        noise_std = self.profile.range_std if noise_std is None else noise_std
        dropout = self.profile.dropout if dropout is None else dropout
        sensor_height = _check_number("sensor_height", sensor_height, 0.1, 5.0)
        distance = _check_number("distance", distance, 0.5, 0.9 * spec.max_range)
        for name, v in (("heading_deg", heading_deg), ("pitch_deg", pitch_deg)):
            if v is not None:
                _check_number(name, v, -360.0, 360.0)
        self.spec = spec
        self.seed = int(seed)
        self.empty_frames = int(empty_frames)
        self.rng = np.random.default_rng(seed)
        rng = self.rng
        self.motion = load_motion(motion, spec.rate_hz)
        mesh = isinstance(body, Phenotype) or (isinstance(body, str) and (body in ("mesh", "mesh-test")
                                                                          or body.startswith("mesh:")))
        if isinstance(body, (BodyShape, Phenotype)):
            shape = body
        elif mesh:
            shape = body_from_spec(body, rng)
        elif body == "original":
            shape = BodyShape()
        elif body == "random":
            shape = BodyShape.random(rng)
        else:
            raise ValueError(f"body must be 'original', 'random', 'mesh', 'mesh-test', 'mesh:name=value,...', "
                             f"a BodyShape or a Phenotype, got {str(body)[:80]!r}")
        self.shape = shape
        self.floor_y = estimate_floor(self.motion) if floor_y is None else float(floor_y)
        if mesh:
            self.body: BodyMesh | MeshBody = build_mesh_body(shape)
            self.gt = mesh_body_motion(self.motion, self.body, floor_y=self.floor_y)
            self.rest_heights = self.body.standing_heights.copy()
        else:
            self.gt = body_motion(self.motion, shape, floor_y=self.floor_y)
            self.body = build_body(self.motion.skeleton, shape)
            ref = reference_pose(self.motion.skeleton, shape)
            self.rest_heights = ref.g_positions[:, 1].copy()  # (J,) standing joint heights on this body
        g_pos, g_rot = self.gt.fk()
        self.g_positions = g_pos  # (F, J, 3)
        self.g_rotations = g_rot  # (F, J, 4)
        self.g_rotm = matrix_from_quat(g_rot)  # (F, J, 3, 3)
        F = self.motion.n_frames
        sample = np.unique(np.linspace(0, F - 1, min(F, 12)).astype(int))
        tops = [self.body.pose(g_pos[f], self.g_rotm[f])[:, 1].max() for f in sample]
        body_top = float(np.max(tops))
        root_xz = g_pos[:, 1][:, [0, 2]]
        self.placement = place_sensor(
            root_xz, rng, distance=distance, sensor_height=sensor_height, floor_y=self.floor_y,
            body_top=body_top, heading_deg=heading_deg, pitch_deg=pitch_deg,
            # a view that is not centred on the horizon (the Mid-360's -7..52 deg) is aimed by its middle
            pitch_offset_deg=pitch_offset_deg - self.profile.v_centre_deg, roll_deg=roll_deg,
            yaw_offset_deg=yaw_offset_deg, spec=spec,
        )
        mount = self.placement.mount
        if isinstance(room, Room):
            self.room = room
        elif room == "random":
            self.room = random_room(
                rng, area_min=root_xz.min(axis=0) - PERFORMER_REACH, area_max=root_xz.max(axis=0) + PERFORMER_REACH,
                sensor_xz=np.array([mount.position[0], mount.position[2]]), floor_y=self.floor_y,
            )
        elif room == "floor":
            self.room = floor_only((float(root_xz[:, 0].mean()), float(root_xz[:, 1].mean())), self.floor_y)
        elif room == "none":
            self.room = Room((), self.floor_y)
        else:
            raise ValueError(f"room must be 'random', 'floor', 'none' or a Room, got {room!r}")
        self.noise = LidarNoise(noise_std, dropout, body_dropout, self.profile.range_std_quadratic)
        self.sensor = make_sensor(self.profile, mount, self.room.mesh(), self.body, self.noise, method=method)

    @property
    def n_clip_frames(self) -> int:
        return self.motion.n_frames

    @property
    def n_frames(self) -> int:
        return self.empty_frames + self.motion.n_frames

    def body_vertices(self, clip_frame: int) -> np.ndarray:
        """World vertices (V, 3) of the body at clip frame k."""
        return self.body.pose(self.g_positions[clip_frame], self.g_rotm[clip_frame])

    def pose(self, clip_frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(g_positions (J, 3), g_rotm (J, 3, 3)) at clip frame k."""
        return self.g_positions[clip_frame], self.g_rotm[clip_frame]

    def scan_clip_frame(self, clip_frame: int | None, rng: np.random.Generator, frame: int = 0) -> Scan:
        """The returns with the body at clip frame k, or of the empty room (None); `frame` is the
        session (or stream) frame, which picks the rays of a time-varying pattern."""
        return self.sensor.scan(None if clip_frame is None else self.pose(clip_frame), rng, frame)

    def scan(self, k: int, rng: np.random.Generator | None = None) -> Scan:
        """Session frame k (the first `empty_frames` show the empty room)."""
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range: the session has {self.n_frames} frames")
        clip_frame = k - self.empty_frames
        return self.scan_clip_frame(clip_frame if clip_frame >= 0 else None, rng or self.rng, k)

    def contacts(self) -> np.ndarray:
        """(F_clip, 2) bool foot contacts (left, right) by the rule above."""
        return foot_contacts(self.g_positions, self.rest_heights, floor_y=self.floor_y,
                             fps=self.spec.rate_hz)


def foot_contacts(
    g_positions: np.ndarray,
    rest_heights: np.ndarray,
    *,
    floor_y: float = 0.0,
    fps: float = 20.0,
    height: float = CONTACT_HEIGHT,
    speed: float = CONTACT_SPEED,
) -> np.ndarray:
    """(F, 2) bool, left and right: ankle or toe low (within `height` of its standing height above
    the floor) and slow (under `speed` m/s, central differences). g_positions (F, J, 3) Bandai joints."""
    idx = {n: BANDAI_JOINTS.index(n) for n in ("Foot_L", "Toes_L", "Foot_R", "Toes_R")}
    F = len(g_positions)
    out = np.zeros((F, 2), dtype=bool)
    for side, (ankle, toe) in enumerate((("Foot_L", "Toes_L"), ("Foot_R", "Toes_R"))):
        planted = np.zeros(F, dtype=bool)
        for name in (ankle, toe):
            p = g_positions[:, idx[name]]  # (F, 3)
            v = np.gradient(p, axis=0) * fps if F > 1 else np.zeros_like(p)
            low = (p[:, 1] - floor_y) - rest_heights[idx[name]] < height
            slow = np.linalg.norm(v, axis=1) < speed
            planted |= low & slow
        out[:, side] = planted
    return out


def simulate_session(
    motion: Motion | str | Path,
    *,
    seed: int = 0,
    empty_frames: int = 0,
    body: str | BodyShape | Phenotype = "original",
    sensor_height: float = 1.0,
    distance: float = 3.0,
    heading_deg: float | None = None,
    pitch_deg: float | None = None,
    pitch_offset_deg: float = 0.0,
    roll_deg: float = 0.0,
    yaw_offset_deg: float = 0.0,
    noise_std: float | None = None,
    dropout: float | None = None,
    body_dropout: float = 0.0,
    room: str | Room = "random",
    floor_y: float | None = None,
    spec: SensorSpec | None = None,
    profile: str | SensorProfile | None = None,
) -> dict[str, np.ndarray]:
    """Simulate a whole session; returns the arrays of a session file (see docs/session-format.md).

    motion: a Motion (resampled to the sensor rate if needed) or a BVH path. body: "original"
    (the clip's skeleton), "random" (drawn from the seed) or a BodyShape: capsule bodies
    (`sim.body`); "mesh" (a phenotype of the training draw, from the seed), "mesh-test" (one of
    the held-out region), "mesh:name=value,..." or a Phenotype: skinned Anny bodies
    (`sim.mesh_body`). heading_deg None: drawn
    from the seed. room: "random" (from the seed), "floor" (a floor only), "none" or a Room.
    Everything random comes from `seed`, so a session is reproducible. profile: a sensor profile
    name (`formats.profiles.PROFILES`) or profile; default the ML-X grid (`spec`). noise_std, dropout
    None: the profile's.
    """
    rig = Rig(motion, seed=seed, empty_frames=empty_frames, body=body, sensor_height=sensor_height,
              distance=distance, heading_deg=heading_deg, pitch_deg=pitch_deg,
              pitch_offset_deg=pitch_offset_deg, roll_deg=roll_deg, yaw_offset_deg=yaw_offset_deg,
              noise_std=noise_std, dropout=dropout, body_dropout=body_dropout, room=room,
              floor_y=floor_y, spec=spec, profile=profile)
    return session_arrays(rig)


def session_arrays(rig: Rig) -> dict[str, np.ndarray]:
    """Scan every frame of a rig and assemble the session dict."""
    E, Fc = rig.empty_frames, rig.n_clip_frames
    F = E + Fc
    scans = [rig.scan(k) for k in range(F)]
    counts = np.array([len(s.points) for s in scans], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(name: str, dtype, width: int | None) -> np.ndarray:
        parts = [getattr(s, name) for s in scans]
        if not parts or offsets[-1] == 0:
            return np.zeros((0, width) if width else (0,), dtype=dtype)
        return np.concatenate(parts).astype(dtype, copy=False)

    def padded(clip: np.ndarray, fill) -> np.ndarray:
        out = np.full((F,) + clip.shape[1:], fill, dtype=clip.dtype)
        out[E:] = clip
        return out

    gt = rig.gt
    return {
        "points": cat("points", np.float32, 3),
        "frame_offsets": offsets,
        "foreground": cat("foreground", bool, None),
        "beam_index": cat("beam_index", np.int32, None),
        "timestamps": np.arange(F, dtype=np.float64) / rig.spec.rate_hz,
        "T_world_sensor": rig.placement.mount.T_world_sensor(),
        "joint_names": np.array(rig.gt.skeleton.names),
        "gt_joint_positions": padded(rig.g_positions, np.nan),
        "gt_contacts": padded(rig.contacts(), False),
        "empty_frames": np.int64(E),
        "sensor": np.array(rig.spec.to_json()),
        "sensor_profile": np.array(rig.profile.to_json()),
        "gt_root_positions": padded(gt.l_translations[:, 1].copy(), np.nan),
        "gt_rotations": padded(gt.l_rotations.copy(), np.nan),
        "gt_offsets": gt.skeleton.offsets.copy(),
        "floor_y": np.float64(rig.floor_y),
        "body": np.array(rig.shape.to_json()),
        "room": np.array(rig.room.to_json()),
        "mount": np.array(rig.placement.to_json()),
        "lidar": np.array(json.dumps(asdict(rig.noise))),
        "seed": np.int64(rig.seed),
    }


def save_session(path: str | Path, session: dict[str, np.ndarray]) -> None:
    """Write a session dict as an uncompressed .npz (``formats.session_file.SessionFile``, checked first)."""
    SessionFile(session).save(path)


def load_session(path: str | Path) -> dict[str, np.ndarray]:
    """Read and check a session file; scalars come back as 0-d arrays (use .item() or str())."""
    return SessionFile.load(path).arrays


def ground_truth_at_rate(clip: Motion | str | Path, shape: BodyShape, floor_y: float, rate_hz: float,
                         sensor_rate_hz: float) -> Motion:
    """The ground truth of a session at another rate (60 Hz for the upsampled stream), from the same
    first frame: the clip resampled to ``rate_hz`` on the session's body (``body_motion``), with the
    root scaled about the same centre as the ``sensor_rate_hz`` ground truth, so that every
    ``rate_hz / sensor_rate_hz``-th frame is the session's ground-truth frame."""
    fast = load_motion(clip, rate_hz)
    gt = body_motion(fast, shape, floor_y=floor_y)
    if not shape.is_original:  # body_motion scales about the clip's mean root: the session's rate's mean
        slow = fold_root(load_motion(clip, sensor_rate_hz))
        centre_slow = slow.l_translations[:, 1].mean(axis=0)
        centre_fast = fold_root(fast).l_translations[:, 1].mean(axis=0)
        shift = (1.0 - shape.leg_scale) * (centre_slow - centre_fast)
        shift[1] = 0.0  # the vertical centre is the floor at both rates
        l_trans = gt.l_translations.copy()
        l_trans[:, 1] += shift
        gt = Motion(gt.skeleton, gt.l_rotations, l_trans, gt.frame_time)
    return gt
