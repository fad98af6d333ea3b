"""Motion augmentations for the training data: left-right mirroring and time warping.

Both act on a `Motion` before it is simulated, so the simulated points and the ground truth stay
consistent (the virtual LiDAR sees the mirrored or warped body). Frames as in `model.kinematics`:
world y up, the character's left is +x when it faces +z, so mirroring is the reflection
M = diag(-1, 1, 1) with `_L` and `_R` joints swapped.

Mirroring keeps the skeleton's own local frames. A joint's mirrored global rotation is
G'_j = M G_sigma(j) N_j, where N_j is a reflection of the joint's local axes (one of x, y, z or all
three flipped), chosen once per skeleton so that the mirrored natural standing pose
(`model.skeleton.standing_rotations`) is the standing pose again and each child's offset maps onto
itself; the root's frame is the world's, N_root = M. Local rotations become N_parent L_sigma(j) N_j
(a proper rotation), offsets N_parent o_sigma(j); every mirrored joint sits exactly at the
reflection of its twin, and mirroring twice is the identity (N_j = N_sigma(j), N N = I).
"""

from __future__ import annotations

import numpy as np

from model.bvh import Motion
from model.rotations import matrix_from_quat, quat_canonical, quat_from_matrix
from model.skeleton import Skeleton, standing_rotations


def twin_index(skeleton: Skeleton) -> np.ndarray:
    """(J,) index of each joint's left-right twin (itself for the centre line)."""
    out = np.arange(skeleton.n_joints)
    for j, name in enumerate(skeleton.names):
        for a, b in (("_L", "_R"), ("_R", "_L")):
            if name.endswith(a):
                twin = name[: -len(a)] + b
                if twin not in skeleton.names:
                    raise ValueError(f"mirror: joint {name!r} has no twin {twin!r}")
                out[j] = skeleton.index(twin)
    return out


_REFLECTIONS = (np.diag([-1.0, 1, 1]), np.diag([1.0, -1, 1]), np.diag([1.0, 1, -1]), -np.eye(3))


def _axis_reflections(skeleton: Skeleton, twin: np.ndarray) -> np.ndarray:
    """(J, 3, 3) N_j: the local-axis reflection of each joint (see the module docstring)."""
    S = matrix_from_quat(standing_rotations())  # (J, 3, 3)
    if len(S) != skeleton.n_joints:
        raise ValueError(f"mirror: the standing pose has {len(S)} joints, the skeleton {skeleton.n_joints}")
    N = np.empty((skeleton.n_joints, 3, 3))
    N[0] = _REFLECTIONS[0]
    for j in range(1, skeleton.n_joints):
        t = int(twin[j])
        if t < j:  # decided with its twin
            N[j] = N[t]
            continue
        best, score = None, np.inf
        for cand in _REFLECTIONS:
            cost = 0.0
            for a, b in ((j, t), (t, j)):
                p = int(skeleton.parents[a])
                r = N[p] @ S[b] @ cand
                cost += float(np.arccos(np.clip((np.trace(r.T @ S[a]) - 1) / 2, -1, 1)))
                for c in skeleton.children(a):
                    cost += 10.0 * float(np.linalg.norm(cand @ skeleton.offsets[twin[c]] - skeleton.offsets[c]))
            if cost < score:
                best, score = cand, cost
        N[j] = best
    return N


def mirror_motion(motion: Motion) -> Motion:
    """The same motion performed mirror-wise (left and right swapped, reflected about x = 0)."""
    sk = motion.skeleton
    twin = twin_index(sk)
    N = _axis_reflections(sk, twin)  # (J, 3, 3)
    par = np.where(sk.parents < 0, 0, sk.parents)
    Np = np.where((sk.parents < 0)[:, None, None], np.eye(3), N[par])  # the parent's reflection; identity for the root
    Np[sk.parents < 0] = _REFLECTIONS[0]  # the root's parent frame is the world: M
    l_mat = matrix_from_quat(motion.l_rotations)[:, twin]  # (F, J, 3, 3)
    l_rot = quat_from_matrix(Np[None] @ l_mat @ N[None])
    l_trans = np.einsum("jab,fjb->fja", Np, motion.l_translations[:, twin])  # (F, J, 3)
    offsets = np.einsum("jab,jb->ja", Np, sk.offsets[twin])
    end_sites = {int(j): N[j] @ np.asarray(sk.end_sites[int(twin[j])])
                 for j in sk.end_sites if int(twin[j]) in sk.end_sites}
    mirrored = Skeleton(sk.names, sk.parents, offsets, end_sites)
    return Motion(mirrored, quat_canonical(l_rot), l_trans, motion.frame_time)


def time_warp(motion: Motion, speed: float, *, fps: float | None = None) -> Motion:
    """The motion played ``speed`` times as fast (0.6-1.6 in training), resampled to ``fps``
    (default: its own rate). Rotations slerp, translations interpolate; bone offsets are constant
    so bone lengths are unchanged."""
    if not np.isfinite(speed) or not 0.1 <= speed <= 10.0:
        raise ValueError(f"time_warp: speed must be in [0.1, 10], got {speed!r}")
    fps = motion.fps if fps is None else fps
    faster = Motion(motion.skeleton, motion.l_rotations, motion.l_translations, motion.frame_time / speed)
    return faster.resample(fps)
