"""The paper's pose features (section 4), in the calibrated world frame, and back.

Global g (17): pelvis position relative to the point cloud's horizontal centroid (x, z; y stays
absolute height), pelvis rotation 6D, pelvis velocity (world, per frame), pelvis angular velocity
(axis-angle of R_t R_{t-1}^T), foot contacts (left, right).
Local x (J' = 20 joints, 15 each): position in the pelvis' frame (`c_`), local rotation 6D,
velocity of that position per frame, local angular velocity (axis-angle of L_t L_{t-1}^T).

Anchoring the pelvis to the observed centroid instead of to the previous prediction keeps the
global translation from drifting: it is re-measured every frame. Predicted character positions
carry the body's dimensions: bone lengths are read off them (`offsets_from_local`).
"""

from __future__ import annotations

import math

import numpy as np

from model.config import LOCAL_JOINTS
from model.kinematics import fk_positions_floats, fk_tree, forward_kinematics
from model.pose import HIPS, local_translations
from model.rotations import (
    axis_angle_from_quat,
    matrix_from_quat,
    matrix_from_sixd_floats,
    quat_apply,
    quat_apply_floats,
    quat_from_matrix_floats,
    quat_inv,
    quat_mul,
    sixd_from_matrix,
)
from model.skeleton import BANDAI_JOINTS, Skeleton

LOCAL_INDEX = np.array([BANDAI_JOINTS.index(n) for n in LOCAL_JOINTS])


def pose_features(
    skeleton: Skeleton,
    root_positions: np.ndarray,
    l_rotations: np.ndarray,
    contacts: np.ndarray,
    centroids: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sequences -> g (F, 17), x (F, 20, 15), and g_positions (F, J, 3).

    root_positions (F, 3) pelvis in world; l_rotations (F, J, 4) with joint_Root identity, so the
    pelvis' local rotation is global; contacts (F, 2); centroids (F, 3) point-cloud centroids.
    Velocities of frame 0 are zero.
    """
    l_trans = local_translations(root_positions, l_rotations, skeleton.offsets, root="origin")
    g_pos, g_rot = forward_kinematics(skeleton.parents, l_trans, l_rotations)
    root_q = g_rot[:, HIPS]
    c_pos = quat_apply(quat_inv(root_q)[:, None], g_pos - g_pos[:, HIPS : HIPS + 1])[:, LOCAL_INDEX]  # (F, 20, 3)
    l_rot = l_rotations[:, LOCAL_INDEX]
    prev = lambda a: np.concatenate([a[:1], a[:-1]], axis=0)
    g = np.concatenate(
        [
            root_positions - centroids * np.array([1.0, 0.0, 1.0]),
            sixd_from_matrix(matrix_from_quat(root_q)),
            root_positions - prev(root_positions),
            axis_angle_from_quat(quat_mul(root_q, quat_inv(prev(root_q)))),
            contacts,
        ],
        axis=-1,
    )
    x = np.concatenate(
        [
            c_pos,
            sixd_from_matrix(matrix_from_quat(l_rot)),
            c_pos - prev(c_pos),
            axis_angle_from_quat(quat_mul(l_rot, quat_inv(prev(l_rot)))),
        ],
        axis=-1,
    )
    return g.astype(np.float32), x.astype(np.float32), g_pos


def offsets_from_local(skeleton: Skeleton, c_pos: np.ndarray) -> np.ndarray:
    """Bone offsets (J, 3) of the body whose character positions are c_pos (20, 3).

    Directions come from the skeleton's rest offsets (every Bandai body shares them); lengths
    from the predicted positions.
    """
    full = np.zeros((len(BANDAI_JOINTS), 3))
    full[LOCAL_INDEX] = c_pos
    lengths = np.linalg.norm(full[LOCAL_INDEX] - full[skeleton.parents[LOCAL_INDEX]], axis=-1)  # (20,)
    rest = skeleton.offsets[LOCAL_INDEX]
    norms = np.linalg.norm(rest, axis=-1)
    offsets = skeleton.offsets.copy()
    ok = norms > 1e-9
    offsets[LOCAL_INDEX[ok]] = rest[ok] / norms[ok, None] * lengths[ok, None]
    return offsets


def decode_pose(
    skeleton: Skeleton, g: np.ndarray, x: np.ndarray, centroid: np.ndarray
) -> dict[str, np.ndarray]:
    """One frame's g (17,), x (20, 15) -> root_position (3,), rotations (J, 4), offsets (J, 3),
    contacts (2,), positions (J, 3). (`PoseDecoder` keeps the skeleton's constants between frames.)"""
    return PoseDecoder(skeleton)(g, x, centroid)


_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_NAN_MATRIX = (math.nan,) * 9


def _matrix(d6: list) -> tuple:
    """The rotation matrix of a 6D rotation; NaN for one with a zero column (no rotation to read)."""
    try:
        return matrix_from_sixd_floats(d6)
    except ZeroDivisionError:
        return _NAN_MATRIX


class PoseDecoder:
    """`decode_pose` for one skeleton: ``PoseDecoder(skeleton)(g, x, centroid)``, the live path's.

    One frame is 21 rotations and 22 joints, so it runs joint by joint on Python floats (the
    `*_floats` functions of `model.rotations`, `model.kinematics.fk_positions_floats`), with the
    skeleton's rest directions found once here. The tests hold it to the same steps in whole-array
    numpy (`matrix_from_sixd`, `quat_from_matrix`, `offsets_from_local`, `forward_kinematics`).
    """

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self._tree = fk_tree(skeleton.parents)
        self._local = LOCAL_INDEX.tolist()
        slot = {j: k for k, j in enumerate(self._local)}
        rest = skeleton.offsets[LOCAL_INDEX]
        norms = np.linalg.norm(rest, axis=-1)
        ok = norms > 1e-9
        dirs = np.zeros_like(rest)
        dirs[ok] = rest[ok] / norms[ok, None]  # as offsets_from_local divides, before the length
        parents = skeleton.parents.tolist()
        # per local joint: its parent's slot in x (-1: the pelvis, the character origin), its rest
        # direction, or None where the rest offset is zero and the skeleton's is kept
        self._bones = [(slot.get(parents[j], -1), tuple(dirs[k].tolist()) if ok[k] else None)
                       for k, j in enumerate(self._local)]
        self._offsets = skeleton.offsets.tolist()

    def __call__(self, g: np.ndarray, x: np.ndarray, centroid: np.ndarray) -> dict[str, np.ndarray]:
        gl, xl = g.tolist(), x.tolist()
        cx, _, cz = np.asarray(centroid, dtype=np.float64).tolist()
        root = (gl[0] + cx, gl[1], gl[2] + cz)  # the pelvis height stays absolute
        J = len(self._offsets)
        mats = [_IDENTITY] * J  # local rotation matrices, row-major
        mats[HIPS] = _matrix(gl[3:9])
        for k, j in enumerate(self._local):
            mats[j] = _matrix(xl[k][3:9])
        rotations = [quat_from_matrix_floats(m) for m in mats]
        offsets = list(self._offsets)
        for k, (j, (parent, direction)) in enumerate(zip(self._local, self._bones)):
            if direction is None:
                continue
            cx, cy, cz = xl[k][:3]
            px, py, pz = xl[parent][:3] if parent >= 0 else (0.0, 0.0, 0.0)
            dx, dy, dz = cx - px, cy - py, cz - pz
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            offsets[j] = (direction[0] * length, direction[1] * length, direction[2] * length)
        # joint_Root (identity) on the floor under the pelvis: the wire form (model.pose).
        l_trans = list(offsets)
        hx, hy, hz = quat_apply_floats(rotations[0], offsets[HIPS])
        l_trans[0] = (root[0] - hx, root[1] - hy, root[2] - hz)
        positions = fk_positions_floats(self._tree, l_trans, mats)
        return {
            "root_position": np.array(root),
            "rotations": np.array(rotations),
            "offsets": np.array(offsets),
            "contacts": np.array([min(max(c, 0.0), 1.0) for c in gl[15:17]]),
            "positions": np.array(positions),
        }


CONTACTS = slice(15, 17)  # the foot contacts in g


class Normaliser:
    """Per-dimension mean and std of g and x; travels with the weights in the checkpoint.

    ``floor`` bounds every std from below (a dimension that hardly varies, such as a bone's
    length in the pelvis' frame, would otherwise weigh its millimetres like another's metres).
    """

    def __init__(self, g_mean, g_std, x_mean, x_std, floor: float = 1e-3):
        self.floor = float(floor)
        self.g_mean, self.g_std = np.asarray(g_mean, np.float32), np.maximum(np.asarray(g_std, np.float32), floor)
        self.x_mean, self.x_std = np.asarray(x_mean, np.float32), np.maximum(np.asarray(x_std, np.float32), floor)

    @classmethod
    def fit(cls, g: np.ndarray, x: np.ndarray, *, floor: float = 1e-3, contact_logits: bool = False) -> Normaliser:
        """Statistics of g (F, 17) and x (F, J, 15). With ``contact_logits`` the contacts are left
        as they are (mean 0, std 1): the network's outputs there are logits, its inputs probabilities."""
        g_mean, g_std = g.mean(0), g.std(0)
        if contact_logits:
            g_mean[CONTACTS], g_std[CONTACTS] = 0.0, 1.0
        return cls(g_mean, g_std, x.mean(0), x.std(0), floor=floor)

    def state(self) -> dict[str, list]:
        return {**{k: getattr(self, k).tolist() for k in ("g_mean", "g_std", "x_mean", "x_std")}, "floor": self.floor}

    @classmethod
    def from_state(cls, s: dict) -> Normaliser:
        return cls(s["g_mean"], s["g_std"], s["x_mean"], s["x_std"], floor=s.get("floor", 1e-3))
