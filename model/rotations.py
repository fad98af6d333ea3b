"""Rotations as small broadcasting numpy functions.

Quaternions are (x, y, z, w), as scipy writes them; matrices act on column vectors (v' = R @ v);
6D is the first two columns of the matrix, (c0, c1) concatenated (Zhou et al. 2019). Euler angles
are intrinsic: order "ZXY" means R = Rz(a0) @ Rx(a1) @ Ry(a2), which is how BVH channel lists
read left to right. Every function takes arrays of any leading shape (...).
"""

from __future__ import annotations

import math

import numpy as np

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    q = np.zeros(shape + (4,))
    q[..., 3] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


quat_inv = quat_conj  # unit quaternions only


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_apply(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_apply_one(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`quat_apply` for one quaternion (4,) and one vector (3,), on Python floats.

    numpy's broadcasting path costs tens of microseconds on single vectors; the live per-frame
    code (IK, the stream's root) calls this instead.
    """
    return np.array(quat_apply_floats(np.asarray(q, dtype=np.float64).tolist(),
                                      np.asarray(v, dtype=np.float64).tolist()))


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The same rotation with w >= 0."""
    return np.where(q[..., 3:] < 0, -q, q)


def quat_unroll(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along a time axis so consecutive quaternions lie in the same hemisphere."""
    q = np.moveaxis(np.array(q, dtype=np.float64), axis, 0)
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    return np.moveaxis(q, 0, axis)


# The rotation matrix of a unit quaternion is linear in its outer product q q^T (16 terms): one
# product and one matrix multiplication instead of eighteen array operations.
_MATRIX_OF_OUTER = np.zeros((16, 9))
for _row, _terms in enumerate((((5, -2), (10, -2)), ((1, 2), (11, -2)), ((2, 2), (7, 2)),
                               ((1, 2), (11, 2)), ((0, -2), (10, -2)), ((6, 2), (3, -2)),
                               ((2, 2), (7, -2)), ((6, 2), (3, 2)), ((0, -2), (5, -2)))):
    for _k, _c in _terms:
        _MATRIX_OF_OUTER[_k, _row] = _c
_EYE_FLAT = np.eye(3).ravel()


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    outer = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (outer @ _MATRIX_OF_OUTER + _EYE_FLAT).reshape(q.shape[:-1] + (3, 3))


_LEFT_INDEX = np.array([[3, 2, 1, 0], [2, 3, 0, 1], [1, 0, 3, 2], [0, 1, 2, 3]])
_LEFT_SIGN = np.array([[1.0, -1, 1, 1], [1, 1, -1, 1], [-1, 1, 1, 1], [-1, -1, -1, 1]])


def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrices L with L @ p = q ⊗ p, for (..., 4) q: one q applied to many p
    (``quat_mul_left``). Row x is (w, -z, y, x), y (z, w, -x, y), z (-y, x, w, z), w (-x, -y, -z, w)."""
    return q[..., _LEFT_INDEX] * _LEFT_SIGN


def quat_mul_left(left: np.ndarray, p: np.ndarray) -> np.ndarray:
    """q ⊗ p for ``left = quat_left_matrix(q)``: (..., 4, 4), (..., 4) -> (..., 4)."""
    return np.einsum("...ik,...k->...i", left, p)


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Shepperd's method: pick the largest of w, x, y, z to divide by."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack([m00, m11, m22, trace], axis=-1)
    choice = np.argmax(candidates, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # w largest
    s = np.sqrt(np.maximum(1.0 + trace, 1e-12)) * 2
    qw = np.stack([(m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
                   (m[..., 1, 0] - m[..., 0, 1]) / s, 0.25 * s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-12)) * 2
    qx = np.stack([0.25 * s, (m[..., 0, 1] + m[..., 1, 0]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
                   (m[..., 2, 1] - m[..., 1, 2]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-12)) * 2
    qy = np.stack([(m[..., 0, 1] + m[..., 1, 0]) / s, 0.25 * s, (m[..., 1, 2] + m[..., 2, 1]) / s,
                   (m[..., 0, 2] - m[..., 2, 0]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-12)) * 2
    qz = np.stack([(m[..., 0, 2] + m[..., 2, 0]) / s, (m[..., 1, 2] + m[..., 2, 1]) / s, 0.25 * s,
                   (m[..., 1, 0] - m[..., 0, 1]) / s], axis=-1)
    q = np.where((choice == 3)[..., None], qw, q)
    q = np.where((choice == 0)[..., None], qx, q)
    q = np.where((choice == 1)[..., None], qy, q)
    q = np.where((choice == 2)[..., None], qz, q)
    return quat_canonical(quat_normalize(q))


def quat_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), angle = norm, radians."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at 0
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle**2 / 48)
    return np.concatenate([axis_angle * k, np.cos(half)], axis=-1)


def axis_angle_from_quat(q: np.ndarray) -> np.ndarray:
    q = quat_canonical(q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., 3:])
    k = np.where(s > 1e-8, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., :3] * k


def sixd_from_matrix(m: np.ndarray) -> np.ndarray:
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def matrix_from_sixd(d6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on the two columns; the third is their cross product."""
    a, b = d6[..., :3], d6[..., 3:]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def _axis_matrix(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        rows = [c, z, s, z, o, z, -s, z, c]
    else:
        rows = [c, -s, z, s, c, z, z, z, o]
    return np.stack(rows, axis=-1).reshape(angle.shape + (3, 3))


def _check_order(order: str) -> tuple[int, int, int]:
    order = order.upper()
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    return _AXIS[order[0]], _AXIS[order[1]], _AXIS[order[2]]


def matrix_from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (..., 3), radians, in `order` (e.g. "ZXY")."""
    i, j, k = _check_order(order)
    angles = np.asarray(angles, dtype=np.float64)
    return _axis_matrix(i, angles[..., 0]) @ _axis_matrix(j, angles[..., 1]) @ _axis_matrix(k, angles[..., 2])


def euler_from_matrix(m: np.ndarray, order: str) -> np.ndarray:
    """Inverse of `matrix_from_euler` (Tait-Bryan orders), middle angle in [-pi/2, pi/2]."""
    i, j, k = _check_order(order)
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    m = np.asarray(m, dtype=np.float64)
    b = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock: a and c turn about the same axis; put it all in a.
    locked = np.abs(sign * m[..., i, k]) > 1 - 1e-9
    if np.any(locked):
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(locked, a_lock, a)
        c = np.where(locked, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def quat_from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    return quat_from_matrix(matrix_from_euler(angles, order))


def euler_from_quat(q: np.ndarray, order: str) -> np.ndarray:
    return euler_from_matrix(matrix_from_quat(q), order)


def unwrap_euler(angles: np.ndarray) -> np.ndarray:
    """Pick, frame by frame along axis 0, the Euler triple closest to the previous one.

    Each Tait-Bryan rotation has two triples, (a, b, c) and (a + pi, pi - b, c + pi), each up to
    multiples of 2 pi; keyframe tools interpolate the numbers, so jumps of 2 pi must not appear.
    """
    out = np.array(angles, dtype=np.float64)
    for t in range(1, len(out)):
        prev = out[t - 1]
        a = out[t]
        alt = np.stack([a[..., 0] + np.pi, np.pi - a[..., 1], a[..., 2] + np.pi], axis=-1)
        best = None
        best_cost = None
        for cand in (a, alt):
            cand = prev + (cand - prev + np.pi) % (2 * np.pi) - np.pi
            cost = np.sum((cand - prev) ** 2, axis=-1)
            if best is None:
                best, best_cost = cand, cost
            else:
                take = cost < best_cost
                best = np.where(take[..., None], cand, best)
                best_cost = np.minimum(cost, best_cost)
        out[t] = best
    return out


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from a (t = 0) to b (t = 1) along the shorter arc."""
    t = np.asarray(t, dtype=np.float64)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    if t.ndim > 0:
        t = t[..., None]  # (...,) -> (..., 1)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    wa = np.where(near, 1 - t, np.sin((1 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def quat_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The shortest rotation taking direction u to direction v (..., 3)."""
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    w = 1.0 + np.sum(u * v, axis=-1, keepdims=True)
    axis = np.cross(u, v)
    # opposite vectors: any perpendicular axis, half-turn
    opposite = w[..., 0] < 1e-9
    if np.any(opposite):
        perp = np.cross(u, np.array([1.0, 0.0, 0.0]))
        small = np.linalg.norm(perp, axis=-1, keepdims=True) < 1e-6
        perp = np.where(small, np.cross(u, np.array([0.0, 1.0, 0.0])), perp)
        axis = np.where(opposite[..., None], perp, axis)
        w = np.where(opposite[..., None], 0.0, w)
    return quat_normalize(np.concatenate([axis, w], axis=-1))


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (radians) of the rotation between two quaternions."""
    d = np.abs(np.sum(a * b, axis=-1))
    return 2 * np.arccos(np.clip(d, -1.0, 1.0))


# --- One rotation on Python floats ---------------------------------------------------------------
# The live path turns one pose a frame, 22 joints: there numpy's per-call cost (microseconds)
# outweighs the arithmetic, and these tuple-in, tuple-out twins of the functions above run
# joint by joint on floats instead. Matrices are 9-tuples, row-major. The array versions are the
# references they are tested against (equal within 1e-9).


def quat_mul_floats(a: tuple, b: tuple) -> tuple:
    """`quat_mul` of two quaternions (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def quat_inv_floats(q: tuple) -> tuple:
    """`quat_inv` of one unit quaternion."""
    return (-q[0], -q[1], -q[2], q[3])


def quat_normalize_floats(q: tuple) -> tuple:
    """`quat_normalize` of one quaternion."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def quat_apply_floats(q: tuple, v: tuple) -> tuple:
    """`quat_apply` of one quaternion (4) to one vector (3)."""
    x, y, z, w = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def matrix_from_quat_floats(q: tuple) -> tuple:
    """`matrix_from_quat` of one quaternion -> 9-tuple, row-major."""
    x, y, z, w = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy))


def quat_from_matrix_floats(m: tuple) -> tuple:
    """`quat_from_matrix` of one 9-tuple (Shepperd's method, the same branch and formulas)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    trace = m00 + m11 + m22
    choice, best = 0, m00  # np.argmax: the first of equal maxima
    if m11 > best:
        choice, best = 1, m11
    if m22 > best:
        choice, best = 2, m22
    if trace > best:
        choice = 3
    if choice == 3:
        s = math.sqrt(max(1.0 + trace, 1e-12)) * 2
        x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s
    elif choice == 0:
        s = math.sqrt(max(1.0 + m00 - m11 - m22, 1e-12)) * 2
        x, y, z, w = 0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
    elif choice == 1:
        s = math.sqrt(max(1.0 + m11 - m00 - m22, 1e-12)) * 2
        x, y, z, w = (m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s
    else:
        s = math.sqrt(max(1.0 + m22 - m00 - m11, 1e-12)) * 2
        x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return (-x, -y, -z, -w) if w < 0 else (x, y, z, w)


def matrix_from_sixd_floats(d6: tuple) -> tuple:
    """`matrix_from_sixd` of one 6D rotation (c0, c1) -> 9-tuple, row-major.

    Raises ZeroDivisionError on a zero column, where the array version gives NaN."""
    a0, a1, a2, b0, b1, b2 = d6
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    x0, x1, x2 = a0 / n, a1 / n, a2 / n
    dot = x0 * b0 + x1 * b1 + x2 * b2
    b0, b1, b2 = b0 - dot * x0, b1 - dot * x1, b2 - dot * x2
    n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    y0, y1, y2 = b0 / n, b1 / n, b2 / n
    return (x0, y0, x1 * y2 - x2 * y1,
            x1, y1, x2 * y0 - x0 * y2,
            x2, y2, x0 * y1 - x1 * y0)
