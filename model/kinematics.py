"""Forward kinematics, and the glossary of frames and units the whole project keeps.

Units
    SI inside: metres, seconds, radians. Centimetres only in BVH files (read and write convert)
    and in reports; degrees only in reports and BVH files.

Quaternions
    (x, y, z, w), as scipy writes them, in code and on the wire. Matrices act on column vectors.

Frames (all right-handed unless said otherwise)
    sensor   the LiDAR's own: x forward, y left, z up (ROS REP 103). Raw returns live here.
    world    after calibration: +y up, floor at y = 0, origin on the floor under the sensor, +z the
             sensor's forward direction projected on the floor, x = y × z (the sensor's left).
             A simulated session's ground truth is in the clip's own world (BVH: y up, metres);
             `T_world_sensor` in the session file links the two.
    local    a joint's frame relative to its parent (prefix `l_`); `g_` marks global (world)
             arrays, `c_` character arrays (relative to the pelvis).
    Unity    left-handed, y up, metres. The conversion, position (x, y, z) -> (-x, y, z) and
             quaternion (x, y, z, w) -> (x, -y, -z, w), lives in one function of the C# client
             (`unity_client/Runtime/Core`), and for VMC output in `server.vmc`.

Skeleton
    The Bandai Namco skeleton: 22 joints, `joint_Root` (static at the origin) -> `Hips` (the
    pelvis, which carries the global translation) -> ... -> `Toes_R`. Its rest pose (all
    rotations zero) has bones along local x: it is not a T-pose; `model.skeleton` gives the T-pose
    reference the stream carries for retargeting.

Frame rate
    20 Hz, the sensor's. BVH clips at other rates are resampled on read when asked.
"""

from __future__ import annotations

import numpy as np

from model.rotations import (
    matrix_from_quat,
    quat_apply,
    quat_apply_floats,
    quat_from_matrix,
    quat_mul,
    quat_mul_floats,
)


def forward_kinematics(
    parents: np.ndarray, l_translations: np.ndarray, l_rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions and rotations.

    parents: (J,) int, -1 for the root, parents[j] < j.
    l_translations: (..., J, 3) each joint's position in its parent's frame (the root's: in world).
    l_rotations: (..., J, 4) local rotations, quaternions (x, y, z, w).
    Returns g_positions (..., J, 3) and g_rotations (..., J, 4).
    """
    parents = np.asarray(parents)
    g_pos = np.empty(np.broadcast_shapes(l_translations.shape, l_rotations.shape[:-1] + (3,)))
    g_rot = np.empty(l_rotations.shape)
    if l_rotations.ndim == 2:  # one pose: 3x3 matrices beat quaternion ops on tiny arrays
        l_mat = matrix_from_quat(l_rotations)
        g_mat = np.empty_like(l_mat)
        for j, p in enumerate(parents):
            if p < 0:
                g_pos[j], g_mat[j] = l_translations[j], l_mat[j]
            else:
                g_pos[j] = g_pos[p] + g_mat[p] @ l_translations[j]
                g_mat[j] = g_mat[p] @ l_mat[j]
        return g_pos, quat_from_matrix(g_mat)
    for j, p in enumerate(parents):
        if p < 0:
            g_pos[..., j, :] = l_translations[..., j, :]
            g_rot[..., j, :] = l_rotations[..., j, :]
        else:
            g_pos[..., j, :] = g_pos[..., p, :] + quat_apply(g_rot[..., p, :], l_translations[..., j, :])
            g_rot[..., j, :] = quat_mul(g_rot[..., p, :], l_rotations[..., j, :])
    return g_pos, g_rot


def fk_positions_from_matrices(parents, l_translations: np.ndarray, l_matrices: np.ndarray) -> np.ndarray:
    """Global joint positions (J, 3) of one pose from local 3x3 rotation matrices (J, 3, 3).

    The live path's FK (decode, smoothing): positions only, no global rotations to convert back.
    Runs on Python floats (`fk_positions_floats`): on one pose numpy's per-call cost is most of
    the time. `forward_kinematics` is the reference it is tested against.
    """
    m = np.asarray(l_matrices, dtype=np.float64)
    g_pos = fk_positions_floats(fk_tree(parents), np.asarray(l_translations, dtype=np.float64).tolist(),
                                m.reshape(len(m), 9).tolist())
    return np.array(g_pos)


def fk_positions_floats(tree: tuple, l_translations: list, l_matrices: list) -> list:
    """`fk_positions_from_matrices` on Python floats: tree from `fk_tree(parents)`, l_translations
    J (x, y, z), l_matrices J 9-sequences (row-major) -> J (x, y, z) global positions."""
    parents, has_children = tree
    g_pos: list = [None] * len(parents)
    g_mat: list = [None] * len(parents)
    for j, p in enumerate(parents):
        if p < 0:
            g_pos[j], g_mat[j] = tuple(l_translations[j]), l_matrices[j]
            continue
        a, b, c, d, e, f, g, h, i = g_mat[p]
        px, py, pz = g_pos[p]
        tx, ty, tz = l_translations[j]
        g_pos[j] = (px + (a * tx + b * ty + c * tz), py + (d * tx + e * ty + f * tz), pz + (g * tx + h * ty + i * tz))
        if has_children[j]:  # a leaf's global rotation is never used
            A, B, C, D, E, F, G, H, I = l_matrices[j]
            g_mat[j] = (a * A + b * D + c * G, a * B + b * E + c * H, a * C + b * F + c * I,
                        d * A + e * D + f * G, d * B + e * E + f * H, d * C + e * F + f * I,
                        g * A + h * D + i * G, g * B + h * E + i * H, g * C + h * F + i * I)
    return g_pos


def fk_positions_quats_floats(tree: tuple, l_translations: list, l_rotations: list) -> list:
    """`fk_positions_floats` from local quaternions: J (x, y, z, w) -> J (x, y, z) global positions."""
    parents, has_children = tree
    g_pos: list = [None] * len(parents)
    g_rot: list = [None] * len(parents)
    for j, p in enumerate(parents):
        if p < 0:
            g_pos[j], g_rot[j] = tuple(l_translations[j]), tuple(l_rotations[j])
            continue
        dx, dy, dz = quat_apply_floats(g_rot[p], l_translations[j])
        px, py, pz = g_pos[p]
        g_pos[j] = (px + dx, py + dy, pz + dz)
        if has_children[j]:  # a leaf's global rotation is never used
            g_rot[j] = quat_mul_floats(g_rot[p], l_rotations[j])
    return g_pos


_TREES: dict[tuple[int, ...], tuple] = {}


def fk_tree(parents) -> tuple:
    """(parents as ints, whether each joint has a child), cached per parents tuple."""
    key = tuple(int(p) for p in parents)
    if key not in _TREES:
        with_children = set(key)
        _TREES[key] = (key, tuple(j in with_children for j in range(len(key))))
    return _TREES[key]


def local_from_global_rotations(parents: np.ndarray, g_rotations: np.ndarray) -> np.ndarray:
    """Inverse of the rotation half of FK: (..., J, 4) global -> local."""
    from model.rotations import quat_inv

    l_rot = np.array(g_rotations, dtype=np.float64)
    for j, p in enumerate(parents):
        if p >= 0:
            l_rot[..., j, :] = quat_mul(quat_inv(g_rotations[..., p, :]), g_rotations[..., j, :])
    return l_rot
