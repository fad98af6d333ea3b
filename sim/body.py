"""The performer's body surface: a posed, closed triangle mesh built from sphere hulls on the bones.

Each body part is the convex hull of a few spheres (a capsule is the hull of two), rigidly
attached to one bone. The spheres are laid out once, anatomically, on a neutral standing
reference pose of the performer's own skeleton (`assets/reference_pose.json`, facing +z, left
+x, up +y, feet flat on the floor), then expressed in the bone's local frame. Posing a frame is
then one rotation and one translation per vertex: `g_rotm[bone] @ v + g_pos[bone]`, batched.

Every part is a closed, consistently oriented (outward) triangle mesh; parts overlap at the
joints, so the body is a union of closed shells (what a ray caster needs), not a single
boolean-merged manifold.

A `BodyShape` changes the skeleton (bone lengths by proportion) and the radii, so one clip can be
seen on many bodies: `body_motion` gives the ground-truth motion on that body (the clip's local
rotations, the new offsets, the root translation scaled by the leg-length ratio about the floor so
that the feet still touch it).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

import model.records as records
from model.bvh import Motion
from model.kinematics import forward_kinematics
from model.pose import local_translations
from model.rotations import matrix_from_quat, quat_apply, quat_between, quat_mul
from model.skeleton import Skeleton

ASSETS = Path(__file__).parent / "assets"
HIPS = "Hips"

# Shape parameter ranges: (low, high) of BodyShape.random; all are unitless scale factors. The
# dataset's actors stand about 1.6 m (head joint 1.41 m): height 0.88-1.25 spans statures of about
# 1.41-2.0 m; girth spans slim to heavy; the limb, torso and width factors change proportions.
SHAPE_RANGES: dict[str, tuple[float, float]] = {
    "height": (0.88, 1.25),          # every bone length and radius
    "girth": (0.80, 1.45),           # radii of torso, neck and limbs (not feet: they stand on the floor)
    "leg_length": (0.90, 1.10),      # thigh, shin and foot, on top of height
    "arm_length": (0.90, 1.10),      # upper arm, forearm and hand
    "torso_length": (0.90, 1.10),    # spine, chest, neck, head height
    "shoulder_width": (0.88, 1.15),  # clavicles, chest width
    "hip_width": (0.88, 1.20),       # hip joints, pelvis width
}


@dataclass(frozen=True)
class BodyShape:
    """Proportions of a simulated performer; all ones is the clip's own skeleton (`--body original`)."""

    height: float = 1.0
    girth: float = 1.0
    leg_length: float = 1.0
    arm_length: float = 1.0
    torso_length: float = 1.0
    shoulder_width: float = 1.0
    hip_width: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or not 0.5 <= v <= 2.0:
                raise ValueError(f"BodyShape.{f.name} must be a number in [0.5, 2], got {v!r}")

    @classmethod
    def random(cls, rng: np.random.Generator) -> BodyShape:
        return cls(**{name: float(rng.uniform(lo, hi)) for name, (lo, hi) in SHAPE_RANGES.items()})

    @property
    def is_original(self) -> bool:
        return all(getattr(self, f.name) == 1.0 for f in fields(self))

    @property
    def leg_scale(self) -> float:
        """How much longer the legs are than the clip's: the root translation scales by this."""
        return self.height * self.leg_length

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> BodyShape:
        return records.from_json(cls, text)


# ---------------------------------------------------------------------------------------------
# Skeleton and motion on a body


def _bone_groups(skeleton: Skeleton) -> dict[int, str]:
    """Which proportion each joint's offset (the bone from its parent to it) belongs to."""
    group = {}
    for j, name in enumerate(skeleton.names):
        base = name.rsplit("_", 1)[0] if name.endswith(("_L", "_R")) else name
        group[j] = {
            "Spine": "torso", "Chest": "torso", "Neck": "torso", "Head": "torso",
            "Shoulder": "shoulder", "UpperArm": "shoulder", "LowerArm": "arm", "Hand": "arm",
            "UpperLeg": "hip", "LowerLeg": "leg", "Foot": "leg", "Toes": "leg",
        }.get(base, "root")
    return group


def scaled_offsets(skeleton: Skeleton, shape: BodyShape) -> np.ndarray:
    """The body's bone offsets (J, 3): the clip's, scaled by the shape's proportions.

    A hip or shoulder offset is split into its part along the spine (scaled like the legs or
    the torso) and its part across (scaled by the width).
    """
    offsets = np.array(skeleton.offsets, dtype=np.float64)
    if shape.is_original:
        return offsets
    h = shape.height
    groups = _bone_groups(skeleton)
    spine_axis = {}  # parent joint -> unit vector along the spine in that joint's frame
    for name, child in ((HIPS, "Spine"), ("Chest", "Neck")):
        if name in skeleton.names and child in skeleton.names:
            v = offsets[skeleton.index(child)]
            spine_axis[skeleton.index(name)] = v / np.linalg.norm(v)
    out = offsets.copy()
    for j, g in groups.items():
        p = skeleton.parents[j]
        if g == "torso":
            out[j] = offsets[j] * h * shape.torso_length
        elif g == "arm":
            out[j] = offsets[j] * h * shape.arm_length
        elif g == "leg":
            out[j] = offsets[j] * shape.leg_scale
        elif g in ("hip", "shoulder") and p in spine_axis:
            a = spine_axis[p]
            along = a * (offsets[j] @ a)
            across = offsets[j] - along
            along_scale = shape.leg_scale if g == "hip" else h * shape.torso_length
            width = shape.hip_width if g == "hip" else shape.shoulder_width
            out[j] = along * along_scale + across * h * width
        elif g == "shoulder":
            out[j] = offsets[j] * h * shape.shoulder_width
        else:
            out[j] = offsets[j] * shape.leg_scale  # the root's rest offset: the pelvis height
    return out


def fold_root(motion: Motion) -> Motion:
    """The same motion with `joint_Root` at the origin and identity, its motion folded into Hips.

    Forward kinematics is unchanged; afterwards the pelvis (joint 1) alone carries the global
    translation and rotation, so `l_translations[:, 1]` is the root position.
    """
    sk = motion.skeleton
    if sk.parents[1] != 0 or sk.children(0) != [1]:
        raise ValueError(f"fold_root: joint 1 ({sk.names[1]!r}) must be the only child of the root")
    l_rot = np.array(motion.l_rotations, dtype=np.float64)
    l_trans = np.array(motion.l_translations, dtype=np.float64)
    l_trans[:, 1] = l_trans[:, 0] + quat_apply(l_rot[:, 0], l_trans[:, 1])
    l_rot[:, 1] = quat_mul(l_rot[:, 0], l_rot[:, 1])
    l_trans[:, 0] = 0.0
    l_rot[:, 0] = [0.0, 0.0, 0.0, 1.0]
    return Motion(sk, l_rot, l_trans, motion.frame_time)


def estimate_floor(motion: Motion, shape: BodyShape | None = None, *, snap: float = 0.02) -> float:
    """The clip's floor height: where the lowest foot joints sit, minus their standing heights.

    The 5th percentile over frames of min(toe height - toe rest height, ankle height - ankle rest
    height), rest heights from the reference pose. Within `snap` of 0 it is 0 (the dataset's floor).
    """
    sk = motion.skeleton
    ref = reference_pose(sk, shape or BodyShape())
    g = motion.global_positions()
    names = [n for n in ("Toes_L", "Toes_R", "Foot_L", "Foot_R") if n in sk.names]
    if not names:
        return 0.0
    idx = [sk.index(n) for n in names]
    lows = g[:, idx, 1] - ref.g_positions[idx, 1]  # (F, 4)
    floor = float(np.percentile(lows.min(axis=1), 5))
    return 0.0 if abs(floor) < snap else floor


def body_motion(motion: Motion, shape: BodyShape, *, floor_y: float = 0.0) -> Motion:
    """Ground-truth motion on the body: the clip's rotations, the body's offsets, the root scaled.

    The root (Hips, after `fold_root`) translation is scaled by the leg-length ratio about the
    floor vertically and about the clip's mean position horizontally, so the feet stay on the
    floor and the stride matches the legs. With the original shape only `fold_root` applies.
    """
    folded = fold_root(motion)
    sk = motion.skeleton
    offsets = scaled_offsets(sk, shape)
    root = folded.l_translations[:, 1]
    if not shape.is_original:
        k = shape.leg_scale
        centre = np.array([root[:, 0].mean(), floor_y, root[:, 2].mean()])
        root = centre + k * (root - centre)
    l_trans = local_translations(root, folded.l_rotations, offsets, root="origin")
    if shape.is_original:
        l_trans[:, 2:] = folded.l_translations[:, 2:]
    return Motion(sk.with_offsets(offsets), folded.l_rotations, l_trans, motion.frame_time)


# ---------------------------------------------------------------------------------------------
# Reference pose


@lru_cache(maxsize=1)
def _reference_data() -> tuple[np.ndarray, float]:
    data = json.loads((ASSETS / "reference_pose.json").read_text())
    return np.asarray(data["l_rotations"], dtype=np.float64), float(data["hips_height"])


def make_reference_pose(motion: Motion, frame: int = 0) -> dict:
    """A neutral standing frame of a clip as the reference pose: root folded, facing +z, at x = z = 0.

    Used to (re)generate `assets/reference_pose.json` from the bundled wave clip's first frame.
    """
    m = fold_root(motion.slice(frame, frame + 1))
    sk = m.skeleton
    g_pos, _ = m.fk()
    left = g_pos[0, sk.index("UpperLeg_L")] - g_pos[0, sk.index("UpperLeg_R")]
    facing = np.cross(left, [0.0, 1.0, 0.0])
    facing[1] = 0.0
    q_yaw = quat_between(facing, np.array([0.0, 0.0, 1.0]))
    l_rot = m.l_rotations[0].copy()
    l_rot[1] = quat_mul(q_yaw, l_rot[1])
    return {
        "source": f"frame {frame}, root folded into Hips, turned to face +z",
        "joint_names": list(sk.names),
        "l_rotations": np.round(l_rot, 8).tolist(),
        "hips_height": round(float(m.l_translations[0, 1, 1]), 6),
    }


@dataclass(frozen=True)
class ReferencePose:
    """The reference pose on one skeleton: g_positions (J, 3), g_rotm (J, 3, 3), world axes."""

    g_positions: np.ndarray
    g_rotm: np.ndarray


def reference_pose(skeleton: Skeleton, shape: BodyShape) -> ReferencePose:
    """The standing reference pose on the body's skeleton (scaled offsets), feet on y = 0."""
    from model.skeleton import BANDAI_JOINTS

    if tuple(skeleton.names) != BANDAI_JOINTS:
        raise ValueError(f"the body model needs the Bandai skeleton ({len(BANDAI_JOINTS)} joints "
                         f"{BANDAI_JOINTS[0]}..{BANDAI_JOINTS[-1]}), got joints {skeleton.names}")
    l_rot, hips_height = _reference_data()
    offsets = scaled_offsets(skeleton, shape)
    l_trans = local_translations(np.array([0.0, hips_height * shape.leg_scale, 0.0]), l_rot, offsets, root="origin")
    g_pos, g_rot = forward_kinematics(skeleton.parents, l_trans, l_rot)
    return ReferencePose(g_pos, matrix_from_quat(g_rot))


# ---------------------------------------------------------------------------------------------
# Parts

# A sphere: (anchor, offset, radius, scaling). The anchor is a joint name or "A>B:t" (the point
# a fraction t from joint A to joint B); the offset is (left, up, forward) metres in the
# reference pose's body axes; scaling "body" multiplies offset by height and radius by
# height * girth, "foot" multiplies both by the leg scale (a foot keeps standing on the floor).
# Parts of the left side are listed; the right side mirrors them (left -> -left, _L -> _R).
Sphere = tuple[str, tuple[float, float, float], float, str]

_PARTS: dict[str, tuple[str, list[Sphere]]] = {
    "pelvis": (HIPS, [
        ("UpperLeg_L", (0.035, 0.01, 0.0), 0.085, "body"),
        ("UpperLeg_R", (-0.035, 0.01, 0.0), 0.085, "body"),
        ("Hips", (0.05, 0.09, -0.005), 0.085, "body"),
        ("Hips", (-0.05, 0.09, -0.005), 0.085, "body"),
        ("Hips", (0.0, -0.01, -0.04), 0.09, "body"),
    ]),
    "abdomen": ("Spine", [
        ("Spine", (0.05, 0.0, 0.0), 0.088, "body"),
        ("Spine", (-0.05, 0.0, 0.0), 0.088, "body"),
        ("Chest", (0.055, 0.0, 0.005), 0.092, "body"),
        ("Chest", (-0.055, 0.0, 0.005), 0.092, "body"),
    ]),
    "chest": ("Chest", [
        ("Chest", (0.055, 0.0, 0.005), 0.095, "body"),
        ("Chest", (-0.055, 0.0, 0.005), 0.095, "body"),
        ("Chest>Neck:0.55", (0.065, 0.0, 0.01), 0.095, "body"),
        ("Chest>Neck:0.55", (-0.065, 0.0, 0.01), 0.095, "body"),
        ("Chest>Neck:0.9", (0.08, 0.0, -0.01), 0.06, "body"),
        ("Chest>Neck:0.9", (-0.08, 0.0, -0.01), 0.06, "body"),
    ]),
    "neck": ("Neck", [
        ("Neck", (0.0, 0.0, -0.005), 0.055, "body"),
        ("Head", (0.0, 0.01, 0.0), 0.05, "body"),
    ]),
    "head": ("Head", [
        ("Head", (0.0, 0.1, 0.02), 0.095, "body"),
        ("Head", (0.0, 0.13, -0.005), 0.085, "body"),
        ("Head", (0.0, 0.03, 0.05), 0.06, "body"),
    ]),
    "shoulder_L": ("Shoulder_L", [
        ("Shoulder_L", (0.0, 0.0, -0.005), 0.05, "body"),
        ("UpperArm_L", (0.0, 0.0, 0.0), 0.055, "body"),
    ]),
    "upper_arm_L": ("UpperArm_L", [
        ("UpperArm_L", (0.0, 0.0, 0.0), 0.052, "body"),
        ("UpperArm_L>LowerArm_L:0.4", (0.0, 0.0, 0.0), 0.048, "body"),
        ("LowerArm_L", (0.0, 0.0, 0.0), 0.04, "body"),
    ]),
    "forearm_L": ("LowerArm_L", [
        ("LowerArm_L", (0.0, 0.0, 0.0), 0.04, "body"),
        ("LowerArm_L>Hand_L:0.3", (0.0, 0.0, 0.0), 0.04, "body"),
        ("Hand_L", (0.0, 0.0, 0.0), 0.028, "body"),
    ]),
    # The hand continues the forearm (t > 1 extrapolates past the wrist); in the reference pose
    # the palm faces the thigh, so the hand's width is along the body's forward axis.
    "hand_L": ("Hand_L", [
        ("Hand_L", (0.0, 0.0, 0.0), 0.028, "body"),
        ("LowerArm_L>Hand_L:1.36", (0.0, 0.0, 0.025), 0.022, "body"),
        ("LowerArm_L>Hand_L:1.36", (0.0, 0.0, -0.025), 0.022, "body"),
        ("LowerArm_L>Hand_L:1.7", (0.0, 0.0, 0.0), 0.016, "body"),
    ]),
    "thigh_L": ("UpperLeg_L", [
        ("UpperLeg_L", (0.0, 0.0, 0.0), 0.082, "body"),
        ("UpperLeg_L>LowerLeg_L:0.35", (0.0, 0.0, 0.005), 0.072, "body"),
        ("LowerLeg_L", (0.0, 0.0, 0.0), 0.05, "body"),
    ]),
    "shin_L": ("LowerLeg_L", [
        ("LowerLeg_L", (0.0, 0.0, 0.0), 0.05, "body"),
        ("LowerLeg_L>Foot_L:0.3", (0.0, 0.0, -0.012), 0.05, "body"),
        ("Foot_L", (0.0, 0.0, 0.0), 0.036, "body"),
    ]),
    # Feet: offsets relative to the ankle and the ball of the foot; heights put the sole on y = 0.
    "foot_L": ("Foot_L", [
        ("Foot_L", (0.0, 0.0, 0.0), 0.038, "foot"),
        ("Foot_L@0.033", (0.0, 0.0, -0.035), 0.033, "foot"),
        ("Toes_L@0.03", (0.025, 0.0, 0.0), 0.03, "foot"),
        ("Toes_L@0.03", (-0.022, 0.0, 0.0), 0.03, "foot"),
    ]),
    "toes_L": ("Toes_L", [
        ("Toes_L@0.028", (0.015, 0.0, 0.0), 0.028, "foot"),
        ("Toes_L@0.028", (-0.015, 0.0, 0.0), 0.028, "foot"),
        ("Toes_L@0.02", (0.0, 0.0, 0.055), 0.02, "foot"),
    ]),
}


def _mirror(spheres: list[Sphere]) -> list[Sphere]:
    def swap(name: str) -> str:
        return name.replace("_L", "\0").replace("_R", "_L").replace("\0", "_R")

    return [(swap(a), (-o[0], o[1], o[2]), r, s) for a, o, r, s in spheres]


def part_table() -> dict[str, tuple[str, list[Sphere]]]:
    """Every part: name -> (bone, spheres), right side mirrored from the left."""
    table = {}
    for name, (bone, spheres) in _PARTS.items():
        table[name] = (bone, spheres)
        if name.endswith("_L"):
            table[name[:-2] + "_R"] = (bone[:-2] + "_R", _mirror(spheres))
    return table


def _anchor(anchor: str, skeleton: Skeleton, ref: ReferencePose, foot_scale: float) -> np.ndarray:
    """A sphere's anchor point in the reference pose's world (3,)."""
    height = None
    if "@" in anchor:  # a joint's point dropped to a fixed height above the floor
        anchor, h = anchor.split("@")
        height = float(h) * foot_scale
    if ">" in anchor:
        ab, t = anchor.split(":")
        a, b = ab.split(">")
        pa, pb = ref.g_positions[skeleton.index(a)], ref.g_positions[skeleton.index(b)]
        p = pa + float(t) * (pb - pa)
    else:
        p = ref.g_positions[skeleton.index(anchor)].copy()
    if height is not None:
        p[1] = height
    return p


@lru_cache(maxsize=8)
def _unit_sphere(n: int) -> np.ndarray:
    """n points spread evenly on the unit sphere (Fibonacci lattice), (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def hull_mesh(centres: np.ndarray, radii: np.ndarray, n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-oriented mesh of the convex hull of spheres: vertices (V, 3), triangles (T, 3)."""
    pts = (centres[:, None, :] + radii[:, None, None] * _unit_sphere(n)[None]).reshape(-1, 3)
    hull = ConvexHull(pts)
    tri = hull.simplices.copy()
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), hull.equations[:, :3]) < 0
    tri[flip] = tri[flip][:, ::-1]
    used, inverse = np.unique(tri, return_inverse=True)
    return pts[used], inverse.reshape(-1, 3).astype(np.int32)


@dataclass(frozen=True)
class BodyMesh:
    """A performer's surface in bone-local coordinates.

    l_vertices (V, 3) each in its bone's frame, vertex_bone (V,) joint index, triangles (T, 3)
    int32, part_names (P,), part_vertices (P + 1,) and part_triangles (P + 1,) offsets of each
    part's vertices and triangles (parts are contiguous), part_bone (P,) joint index.
    """

    l_vertices: np.ndarray
    vertex_bone: np.ndarray
    triangles: np.ndarray
    part_names: tuple[str, ...]
    part_vertices: np.ndarray
    part_triangles: np.ndarray
    part_bone: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.l_vertices)

    def pose(self, g_positions: np.ndarray, g_rotm: np.ndarray) -> np.ndarray:
        """World vertices (V, 3) for one frame: g_positions (J, 3), g_rotm (J, 3, 3)."""
        R = g_rotm[self.vertex_bone]  # (V, 3, 3)
        return np.einsum("vij,vj->vi", R, self.l_vertices) + g_positions[self.vertex_bone]

    def pose_naive(self, g_positions: np.ndarray, g_rotations: np.ndarray) -> np.ndarray:
        """The obviously correct version of `pose`, with quaternions (J, 4), vertex by vertex."""
        out = np.empty_like(self.l_vertices)
        for v in range(self.n_vertices):
            j = self.vertex_bone[v]
            out[v] = quat_apply(g_rotations[j], self.l_vertices[v]) + g_positions[j]
        return out


def build_body(skeleton: Skeleton, shape: BodyShape, *, points_per_sphere: int = 32) -> BodyMesh:
    """The body mesh of `shape` on the clip's skeleton (its offsets are scaled by the shape)."""
    ref = reference_pose(skeleton, shape)
    body_scale, foot_scale = shape.height, shape.leg_scale
    verts, bones, tris, names, offsets, v_offsets, part_bone = [], [], [], [], [0], [0], []
    n_v = 0
    for name, (bone, spheres) in part_table().items():
        j = skeleton.index(bone)
        centres, radii = [], []
        for anchor, off, r, scaling in spheres:
            if scaling == "body":
                s_off, s_r = body_scale, body_scale * shape.girth
            else:
                s_off, s_r = foot_scale, foot_scale
            centres.append(_anchor(anchor, skeleton, ref, foot_scale) + np.asarray(off) * s_off)
            radii.append(r * s_r)
        g_v, tri = hull_mesh(np.asarray(centres), np.asarray(radii), points_per_sphere)
        # world -> bone: R^T (p - origin), rows of (V, 3) @ R == (R^T v) per row
        l_v = (g_v - ref.g_positions[j]) @ ref.g_rotm[j]
        verts.append(l_v)
        bones.append(np.full(len(l_v), j, dtype=np.int64))
        tris.append(tri + n_v)
        n_v += len(l_v)
        v_offsets.append(n_v)
        names.append(name)
        offsets.append(offsets[-1] + len(tri))
        part_bone.append(j)
    return BodyMesh(
        np.concatenate(verts), np.concatenate(bones), np.concatenate(tris).astype(np.int32),
        tuple(names), np.asarray(v_offsets, dtype=np.int64), np.asarray(offsets, dtype=np.int64),
        np.asarray(part_bone, dtype=np.int64),
    )
