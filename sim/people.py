"""Several performers before one simulated sensor: each clip on its own path, each on its own body.

``PeopleRig(clips, layout=...)`` puts clip i on path i of a layout (the sensor at the world
origin, looking along +z, the floor at y = 0): the clip's pelvis follows the path, plus its own
sway about the straight line from its first to its last position (its net travel is replaced by
the path's). Each performer is a ``sim.session.Rig`` of their own (body, ground truth, contacts);
one mount and one room are shared, and each frame every ray keeps the nearest of the room and the
bodies, so a performer behind another is hidden by them ray by ray.

Layouts (metres, (x, z) from start to end over the take):

- ``cross``: two walk diagonally across the room and pass each other half a metre apart in
  depth, the far one hidden behind the near one in the middle of the take; a third walks towards
  the sensor on their left;
- ``behind``: one walks across at 2.8 m, the other the opposite way at 4.5 m, hidden in the
  middle; a third at 5.5 m;
- ``meet``: they walk towards each other and stop 0.6 m apart (pelvis to pelvis), then stay; a
  third comes from behind to 0.6 m behind the gap.

The session file holds, beside the usual keys (the first performer's as the one-person keys), the
``person`` (P,) label of every return (0 the room, i + 1 performer i) and each performer's ground
truth under ``people_*`` (docs/session-format.md).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from formats.profiles import get_profile
from model.bvh import Motion, read_bvh
from sim.body import estimate_floor, fold_root
from sim.lidar import LidarNoise, Mount, kept_returns, make_sensor
from sim.room import floor_only, random_room
from sim.session import PERFORMER_REACH, Rig, load_motion, place_sensor

LAYOUTS: dict[str, tuple[tuple[tuple[float, float], tuple[float, float], float], ...]] = {
    # ((x0, z0), (x1, z1), the fraction of the take the walk lasts; then they stand)
    "cross": (((-1.6, 2.6), (1.6, 4.0), 1.0), ((1.6, 3.1), (-1.6, 4.5), 1.0), ((-2.2, 5.0), (-2.0, 2.8), 1.0)),
    "behind": (((-1.5, 2.8), (1.5, 2.8), 1.0), ((1.5, 4.5), (-1.5, 4.5), 1.0), ((-1.2, 5.5), (1.2, 5.5), 1.0)),
    "meet": (((-1.8, 3.5), (-0.3, 3.5), 0.6), ((1.8, 3.5), (0.3, 3.5), 0.6), ((0.0, 5.5), (0.0, 4.1), 0.6)),
}
MAX_PERFORMERS = len(LAYOUTS["cross"])


def on_path(motion: Motion, start: tuple[float, float], end: tuple[float, float], share: float = 1.0) -> Motion:
    """The clip with its pelvis on the path from ``start`` to ``end`` (world x, z) over the first
    ``share`` of its frames (then standing at ``end``), its floor at y = 0; the clip's own sway about
    its straight travel is kept."""
    floor = estimate_floor(motion)
    folded = fold_root(motion)
    l_trans = folded.l_translations.copy()
    root = l_trans[:, 1]  # (F, 3) the pelvis
    F = len(root)
    u = np.clip(np.arange(F) / max(1.0, share * (F - 1)), 0.0, 1.0)[:, None]  # (F, 1) progress on the path
    line = root[0, [0, 2]] + np.linspace(0.0, 1.0, F)[:, None] * (root[-1, [0, 2]] - root[0, [0, 2]])
    sway = root[:, [0, 2]] - line  # (F, 2)
    path = np.asarray(start, dtype=np.float64) + u * (np.asarray(end, dtype=np.float64) - np.asarray(start))
    root[:, [0, 2]] = path + sway
    root[:, 1] -= floor
    return Motion(folded.skeleton, folded.l_rotations, l_trans, folded.frame_time)


class PeopleRig:
    """Several performers (``Rig`` each) before one sensor; ``scan(k, rng)`` gives frame k's
    returns and the performer of each (0: the room)."""

    def __init__(self, clips: list[Motion | str | Path], *, layout: str = "cross", seed: int = 0,
                 empty_frames: int = 0, bodies: list[str] | str = "original", profile: str | None = None,
                 sensor_height: float = 1.0, room: str = "random", noise_std: float | None = None,
                 dropout: float | None = None, body_dropout: float = 0.0, only: int | None = None) -> None:
        if not 1 <= len(clips) <= MAX_PERFORMERS:
            raise ValueError(f"give 1 to {MAX_PERFORMERS} clips, got {len(clips)}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        if only is not None and not 0 <= only < len(clips):
            raise ValueError(f"only={only!r}: there are {len(clips)} performers")
        self.profile = get_profile(profile)
        spec = self.profile.spec()
        self.spec = spec
        self.layout = layout
        self.seed = int(seed)
        self.empty_frames = int(empty_frames)
        self.rng = np.random.default_rng(seed)
        bodies = [bodies] * len(clips) if isinstance(bodies, str) else list(bodies)
        if len(bodies) != len(clips):
            raise ValueError(f"{len(bodies)} bodies for {len(clips)} clips")
        motions = []
        for clip in clips:
            m = read_bvh(clip, fps=spec.rate_hz) if isinstance(clip, str | Path) else load_motion(clip, spec.rate_hz)
            motions.append(m)
        F = min(m.n_frames for m in motions)  # the take lasts as long as the shortest clip
        self.rigs: list[Rig] = []
        for i, (m, body) in enumerate(zip(motions, bodies, strict=True)):
            start, end, share = LAYOUTS[layout][i]
            moved = on_path(m.slice(0, F), start, end, share)
            self.rigs.append(Rig(moved, seed=self.seed + 1 + i, body=body, room="none", floor_y=0.0,
                                 heading_deg=0.0, profile=self.profile, distance=3.0))
        self.only = only  # simulate this performer alone (the others' bodies are not cast): the baseline
        roots = np.concatenate([r.g_positions[:, 1][:, [0, 2]] for r in self.rigs])  # (n F, 2)
        tops = max(float(r.g_positions[:, :, 1].max()) + 0.15 for r in self.rigs)
        depth = float(roots[:, 1].mean())
        self.placement = place_sensor(roots, self.rng, distance=depth, sensor_height=sensor_height, floor_y=0.0,
                                      body_top=tops, heading_deg=0.0, spec=spec,
                                      pitch_offset_deg=-self.profile.v_centre_deg)
        mount: Mount = self.placement.mount
        if room == "random":
            self.room = random_room(self.rng, area_min=roots.min(axis=0) - PERFORMER_REACH,
                                    area_max=roots.max(axis=0) + PERFORMER_REACH,
                                    sensor_xz=np.array([mount.position[0], mount.position[2]]), floor_y=0.0)
        elif room == "floor":
            self.room = floor_only((float(roots[:, 0].mean()), float(roots[:, 1].mean())), 0.0)
        else:
            raise ValueError(f"room must be 'random' or 'floor', got {room!r}")
        noise_std = self.profile.range_std if noise_std is None else noise_std
        dropout = self.profile.dropout if dropout is None else dropout
        self.noise = LidarNoise(noise_std, dropout, body_dropout, self.profile.range_std_quadratic)
        mesh = self.room.mesh()
        self.sensors = [make_sensor(self.profile, mount, mesh, r.body, self.noise) for r in self.rigs]
        self.n_clip_frames = F

    @property
    def n_people(self) -> int:
        return len(self.rigs)

    @property
    def n_frames(self) -> int:
        return self.empty_frames + self.n_clip_frames

    def _rays(self, frame: int) -> tuple[np.ndarray, float, float]:
        """(sensor-frame ray directions (R, 3) float32, min range, max range) of a frame."""
        sensor = self.sensors[0]
        if hasattr(sensor, "profile"):
            return sensor.rays(frame)[0], self.profile.min_range, self.profile.max_range
        return sensor._s_dirs32, self.spec.min_range, self.spec.max_range

    def scan(self, k: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Session frame k: (points (P, 3) float32 sensor frame, person (P,) int8: 0 the room, i + 1
        performer i, beam index (P,) int32)."""
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range: the session has {self.n_frames} frames")
        rng = self.rng if rng is None else rng
        clip_frame = k - self.empty_frames
        s_dirs, min_range, max_range = self._rays(k)
        t = None
        person = None
        for i, (rig, sensor) in enumerate(zip(self.rigs, self.sensors, strict=True)):
            cast = clip_frame >= 0 and (self.only is None or self.only == i)
            pose = rig.pose(clip_frame) if cast else None
            args = (pose,) if not hasattr(sensor, "profile") else (pose, k)
            t_i, fg_i = sensor.true_ranges(*args)
            if t is None:
                t, person = t_i.copy(), np.where(fg_i, i + 1, 0).astype(np.int8)
                continue
            nearer = fg_i & (t_i < t)
            t[nearer] = t_i[nearer]
            person[nearer] = i + 1
        beams = kept_returns(t, person > 0, min_range, max_range, self.noise, rng)
        r = t[beams]
        std = self.noise.range_std + self.noise.range_std_quadratic * np.square(r)
        if np.any(std > 0):
            r = r + (std * rng.standard_normal(len(r))).astype(np.float32)
        points = np.take(s_dirs, beams, axis=0).astype(np.float32)
        points *= r[:, None].astype(np.float32)
        return points, person[beams], beams.astype(np.int32)


def people_session_arrays(rig: PeopleRig) -> dict[str, np.ndarray]:
    """Scan every frame of a ``PeopleRig`` -> the session dict (docs/session-format.md)."""
    E, Fc, n = rig.empty_frames, rig.n_clip_frames, rig.n_people
    F = E + Fc
    scans = [rig.scan(k) for k in range(F)]
    counts = np.array([len(s[0]) for s in scans], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    points = np.concatenate([s[0] for s in scans]).astype(np.float32) if offsets[-1] else np.zeros((0, 3), np.float32)
    person = np.concatenate([s[1] for s in scans]).astype(np.int8) if offsets[-1] else np.zeros(0, np.int8)
    beams = np.concatenate([s[2] for s in scans]).astype(np.int32) if offsets[-1] else np.zeros(0, np.int32)

    def padded(clip: np.ndarray, fill) -> np.ndarray:
        out = np.full((F,) + clip.shape[1:], fill, dtype=clip.dtype)
        out[E:] = clip
        return out

    per = {
        "people_gt_joint_positions": np.stack([padded(r.g_positions, np.nan) for r in rig.rigs]),
        "people_gt_root_positions": np.stack([padded(r.gt.l_translations[:, 1].copy(), np.nan) for r in rig.rigs]),
        "people_gt_rotations": np.stack([padded(r.gt.l_rotations.copy(), np.nan) for r in rig.rigs]),
        "people_gt_contacts": np.stack([padded(r.contacts(), False) for r in rig.rigs]),
        "people_gt_offsets": np.stack([r.gt.skeleton.offsets.copy() for r in rig.rigs]),
    }
    first = rig.rigs[0]
    return {
        "points": points,
        "frame_offsets": offsets,
        "foreground": person > 0,
        "person": person,
        "beam_index": beams,
        "timestamps": np.arange(F, dtype=np.float64) / rig.spec.rate_hz,
        "T_world_sensor": rig.placement.mount.T_world_sensor(),
        "joint_names": np.array(first.gt.skeleton.names),
        "gt_joint_positions": per["people_gt_joint_positions"][0],
        "gt_contacts": per["people_gt_contacts"][0],
        "gt_root_positions": per["people_gt_root_positions"][0],
        "gt_rotations": per["people_gt_rotations"][0],
        "gt_offsets": per["people_gt_offsets"][0],
        **per,
        "people": np.int64(n),
        "people_layout": np.array(rig.layout),
        "people_body": np.array(json.dumps([json.loads(r.shape.to_json()) for r in rig.rigs])),
        "empty_frames": np.int64(E),
        "sensor": np.array(rig.spec.to_json()),
        "sensor_profile": np.array(rig.profile.to_json()),
        "floor_y": np.float64(0.0),
        "body": np.array(first.shape.to_json()),
        "room": np.array(rig.room.to_json()),
        "mount": np.array(rig.placement.to_json()),
        "lidar": np.array(json.dumps(asdict(rig.noise))),
        "seed": np.int64(rig.seed),
    }


def gt_bvh_paths(path: str | Path, n: int) -> list[Path]:
    """Where ``--gt-bvh G.bvh`` writes each performer's ground truth: G.p1.bvh, G.p2.bvh, ... (one
    performer: G.bvh)."""
    path = Path(path)
    if n == 1:
        return [path]
    return [path.with_name(f"{path.stem}.p{i + 1}{path.suffix}") for i in range(n)]
