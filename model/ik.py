"""Foot-contact post-processing: lock planted feet, reach them with analytic two-bone leg IK.

The paper (section 7.4) corrects foot sliding with the predicted contact labels: "the target foot
position is determined by interpolating between the previous and the output foot positions", and
inverse kinematics moves the foot there. This module is that step, causal and stateful, one frame
at a time:

    in contact (prob > threshold), frame t:
        onset (not in contact at t-1):  target = predicted foot position
        held:                           target = lerp(previous output foot, predicted foot, blend)
    out of contact:
        target = predicted + gap, the gap (last output - last prediction) times (1 - release)
        (release = 1: back on the prediction at once, as the paper's rule does; the default eases
        out over a few frames so the foot does not pop)

Two gates keep the correction from hurting when the network's contact is wrong or its foot
moves on purpose: a foot is locked only while its contact probability exceeds `confidence` (at
least `threshold`), and the target never leaves the predicted foot by more than `max_correction`
metres (a held target farther away is pulled onto that sphere, so the lock slides with the
network's foot instead of fighting it). The IK therefore moves an ankle by at most
`max_correction`.

`blend` is the weight of the prediction: 0 pins the foot where it landed (no sliding at all, but a
foot the network moves on purpose lags until it lifts), 1 is no correction. While held, the rule
is an exponential smoother of the foot position with time constant about 1 / blend frames: on a
prediction that wobbles independently from frame to frame, the output's frame-to-frame motion
shrinks by blend / sqrt(2 - blend) (0.07 for the default 0.1) and its position noise by
sqrt(blend / (2 - blend)) (0.23), while a steady drift still gets through after a lag of
drift * (1 - blend) / blend. Contacts last a few to a few tens of frames, so a small blend
removes most of both.

The foot joint (`Foot_L` / `Foot_R`, the ankle) is the one placed; the foot keeps its predicted
global rotation, so the toes go where the ankle goes and do not swing. Only the three leg joints'
local rotations change; the pelvis, the body and the contacts are the network's.

See `model.kinematics` for frames and units.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from model.rotations import quat_apply_floats, quat_inv_floats, quat_mul_floats, quat_normalize_floats
from model.skeleton import Skeleton

_EPS = 1e-9


def two_bone_ik(
    g_hip: np.ndarray,
    g_knee: np.ndarray,
    g_foot: np.ndarray,
    g_hip_rot: np.ndarray,
    g_knee_rot: np.ndarray,
    target: np.ndarray,
    pole: np.ndarray | None = None,
    *,
    eps: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """New global rotations (hip, knee) that put the foot at `target`, by the law of cosines.

    g_hip, g_knee, g_foot: (3,) global joint positions (upper leg, lower leg, foot); g_hip_rot,
    g_knee_rot: (4,) their global rotations (of the upper and lower leg joints); target: (3,);
    pole: (3,) a point the knee should point at (the bend lies in the plane of hip, target and
    pole), or None to keep the knee's current bend plane turned by the shortest arc.
    Returns (g_hip_rot', g_knee_rot'), both (4,). The hip stays where it is; bone lengths are kept.

    The knee opens or closes about the leg's current hinge axis (so the knee stays a hinge), then
    the whole leg turns about the hip by the shortest arc from the foot to the target, then twists
    about the hip-target line toward the pole. Targets out of reach, farther than the two bones'
    total length or nearer than their difference, get the leg stretched (or folded) as far as
    possible toward them, `eps` short of the limit; the result is always finite.
    """
    a, b, c, t, hr, kr = (tuple(np.asarray(x, dtype=np.float64).tolist())
                          for x in (g_hip, g_knee, g_foot, target, g_hip_rot, g_knee_rot))
    p = None if pole is None else tuple(np.asarray(pole, dtype=np.float64).tolist())
    hip_rot, knee_rot = _two_bone_ik(a, b, c, hr, kr, t, p, eps)
    return np.array(hip_rot), np.array(knee_rot)


# The solver runs twice a frame on one leg: on Python floats (tuples), since numpy's per-call cost
# on (3,) arrays would be most of its time. Quaternion products and rotations are the
# `model.rotations` float kernels; the vector arithmetic is below.
def _two_bone_ik(a: tuple, b: tuple, c: tuple, g_hip_rot: tuple, g_knee_rot: tuple, t: tuple,
                 pole: tuple | None, eps: float = 1e-6) -> tuple[tuple, tuple]:
    if not all(map(math.isfinite, a + b + c + t)):
        raise ValueError(f"two_bone_ik: non-finite input, hip {a}, knee {b}, foot {c}, target {t}")
    ab_v, bc_v, ac_v = _sub(b, a), _sub(c, b), _sub(c, a)
    ab, l_ab = _unit(ab_v)
    bc, l_bc = _unit(bc_v)
    if l_ab < eps or l_bc < eps:
        raise ValueError(f"two_bone_ik: bone lengths {l_ab:.3g}, {l_bc:.3g} m; both must be > {eps}")
    ac, l_ac = _unit(ac_v)
    at, l_at = _unit(_sub(t, a))
    if l_at < _EPS:  # target on the hip: any direction is as good, keep the current one
        at = ac if l_ac > _EPS else ab
    l_at = min(max(l_at, abs(l_ab - l_bc) + eps), l_ab + l_bc - eps)

    # The hinge axis: the normal of the plane the leg bends in now; for a straight leg, the
    # plane toward the pole; failing that, any.
    axis, n = _unit(_cross(ac_v, ab_v))
    if n < 1e-6 * l_ab * l_bc:
        if pole is not None:
            axis, n = _unit(_cross(ac_v, _sub(pole, a)))
        if n < _EPS:
            axis = _any_perpendicular(ac if l_ac > _EPS else ab)

    # 1. Bend: hip-side angle (foot line vs thigh) and knee angle to what the new length needs.
    hip_now = _angle(ac, ab) if l_ac > _EPS else 0.0
    knee_now = _angle((-ab[0], -ab[1], -ab[2]), bc)
    hip_new = math.acos(min(max((l_ab**2 + l_at**2 - l_bc**2) / (2 * l_ab * l_at), -1.0), 1.0))
    knee_new = math.acos(min(max((l_ab**2 + l_bc**2 - l_at**2) / (2 * l_ab * l_bc), -1.0), 1.0))
    r_hip = _about(axis, hip_new - hip_now)
    r_knee = _about(axis, knee_new - knee_now)  # about the knee, after the hip's turn (same axis)
    hip_rot = quat_mul_floats(r_hip, g_hip_rot)
    knee_rot = quat_mul_floats(r_knee, quat_mul_floats(r_hip, g_knee_rot))
    knee = _add(a, quat_apply_floats(r_hip, ab_v))
    foot = _add(knee, quat_apply_floats(quat_mul_floats(r_knee, r_hip), bc_v))

    # 2. Swing: the foot line onto the target line.
    r_swing = _between(_sub(foot, a), at)
    hip_rot = quat_mul_floats(r_swing, hip_rot)
    knee_rot = quat_mul_floats(r_swing, knee_rot)
    knee = _add(a, quat_apply_floats(r_swing, _sub(knee, a)))

    # 3. Twist about the hip-target line so the knee points at the pole.
    if pole is not None:
        ka, pa = _sub(knee, a), _sub(pole, a)
        k, p = _dot(ka, at), _dot(pa, at)
        k_dir, k_n = _unit((ka[0] - k * at[0], ka[1] - k * at[1], ka[2] - k * at[2]))
        p_dir, p_n = _unit((pa[0] - p * at[0], pa[1] - p * at[1], pa[2] - p * at[2]))
        if k_n > 1e-6 and p_n > 1e-6:
            r_twist = _about(at, math.atan2(_dot(_cross(k_dir, p_dir), at), _dot(k_dir, p_dir)))
            hip_rot = quat_mul_floats(r_twist, hip_rot)
            knee_rot = quat_mul_floats(r_twist, knee_rot)
    return quat_normalize_floats(hip_rot), quat_normalize_floats(knee_rot)


def _add(u: tuple, v: tuple) -> tuple:
    return (u[0] + v[0], u[1] + v[1], u[2] + v[2])


def _sub(u: tuple, v: tuple) -> tuple:
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _dot(u: tuple, v: tuple) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross(u: tuple, v: tuple) -> tuple:
    ux, uy, uz = u
    vx, vy, vz = v
    return (uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx)


def _unit(v: tuple) -> tuple[tuple, float]:
    """(v / |v|, |v|); the zero vector for a vector shorter than 1e-9."""
    x, y, z = v
    n = math.sqrt(x * x + y * y + z * z)
    return ((x / n, y / n, z / n) if n > _EPS else (0.0, 0.0, 0.0)), n


def _angle(u: tuple, v: tuple) -> float:
    """Angle (radians) between two unit vectors."""
    return math.acos(min(max(_dot(u, v), -1.0), 1.0))


def _about(axis: tuple, angle: float) -> tuple:
    """The rotation by `angle` about the unit `axis`, (x, y, z, w)."""
    s = math.sin(0.5 * angle)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(0.5 * angle))


def _between(u: tuple, v: tuple) -> tuple:
    """Shortest-arc rotation taking direction u to direction v (any lengths > 0)."""
    u, v = _unit(u)[0], _unit(v)[0]
    w = 1.0 + _dot(u, v)
    if w < 1e-9:  # opposite: a half turn about any perpendicular
        return (*_any_perpendicular(u), 0.0)
    return quat_normalize_floats((*_cross(u, v), w))


def _any_perpendicular(v: tuple) -> tuple:
    trial = (1.0, 0.0, 0.0) if abs(v[0]) < 0.9 else (0.0, 1.0, 0.0)
    return _unit(_cross(v, trial))[0]


@dataclasses.dataclass(frozen=True)
class LegChain:
    """Joint indices of one leg: upper leg (hip joint), lower leg (knee), foot (ankle), toes."""

    upper: int
    lower: int
    foot: int
    toes: int | None

    @classmethod
    def from_skeleton(cls, skeleton: Skeleton, side: str) -> LegChain:
        upper = skeleton.index(f"UpperLeg_{side}")
        lower = skeleton.index(f"LowerLeg_{side}")
        foot = skeleton.index(f"Foot_{side}")
        toes = skeleton.index(f"Toes_{side}") if f"Toes_{side}" in skeleton.names else None
        if skeleton.parents[lower] != upper or skeleton.parents[foot] != lower:
            raise ValueError(f"skeleton: leg {side} is not a chain UpperLeg -> LowerLeg -> Foot")
        return cls(upper, lower, foot, toes)


def _checked_arrays(frame: Any, n_joints: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rotations (J, 4), offsets (J, 3), contacts (2,), root position (3,)) of a PoseFrame, float64;
    ValueError naming what is wrong."""
    rotations = np.asarray(frame.rotations, dtype=np.float64)
    offsets = np.asarray(frame.offsets, dtype=np.float64)
    J = n_joints
    if rotations.shape != (J, 4) or offsets.shape != (J, 3):
        raise ValueError(
            f"FootContactIK: rotations {rotations.shape}, offsets {offsets.shape}; need ({J}, 4), ({J}, 3)"
        )
    contacts = np.asarray(frame.contacts, dtype=np.float64).reshape(-1)
    if contacts.shape != (2,):
        raise ValueError(f"FootContactIK: contacts shape {contacts.shape}, need (2,)")
    root = np.asarray(frame.root_position, dtype=np.float64)
    if not (np.all(np.isfinite(rotations)) and np.all(np.isfinite(offsets)) and np.all(np.isfinite(root))):
        raise ValueError("FootContactIK: frame has non-finite rotations, offsets or root position")
    return rotations, offsets, contacts, root


class FootContactIK:
    """Causal foot locking on a stream of PoseFrames (see the module docstring for the rule).

    skeleton: gives the parents and the leg joints (`UpperLeg_L` ... `Foot_R`); the bone offsets
    come from each frame. blend: weight of the predicted foot while held (0..1). threshold: a
    contact probability above it means planted. release: fraction of the remaining gap closed
    per frame once a foot lifts (1 = snap back at once). confidence: the contact probability a
    foot needs to be locked (at least threshold). max_correction: the furthest (metres) the
    target may be from the predicted foot.
    """

    SIDES = ("L", "R")

    def __init__(self, skeleton: Skeleton, *, blend: float = 0.5, threshold: float = 0.5, release: float = 0.5,
                 confidence: float = 0.5, max_correction: float = 0.03):
        for name, v in (("blend", blend), ("threshold", threshold), ("release", release), ("confidence", confidence)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"FootContactIK: {name} must be in [0, 1], got {v!r}")
        if not (math.isfinite(max_correction) and max_correction > 0.0):
            raise ValueError(f"FootContactIK: max_correction must be a positive distance (m), got {max_correction!r}")
        self.confidence = max(float(confidence), float(threshold))
        self.max_correction = float(max_correction)
        if release <= 0.0:
            raise ValueError("FootContactIK: release must be > 0 (0 would never let a lifted foot go)")
        self.skeleton = skeleton
        self.blend = float(blend)
        self.threshold = float(threshold)
        self.release = float(release)
        self.legs = tuple(LegChain.from_skeleton(skeleton, s) for s in self.SIDES)
        needed: set[int] = set()
        for leg in self.legs:
            for j in (leg.upper, leg.lower, leg.foot, leg.toes):
                while j is not None and j >= 0 and j not in needed:
                    needed.add(j)
                    j = int(skeleton.parents[j])
        self._chain = sorted(needed)  # parents come before children
        self._parents = skeleton.parents.tolist()
        self._hips = skeleton.index("Hips")
        self.reset()

    def reset(self) -> None:
        self._prev_foot: list[tuple | None] = [None, None]  # last output foot position (x, y, z)
        self._in_contact = [False, False]
        self._gap = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]  # output - predicted foot, while releasing

    def targets(self, predicted_feet: np.ndarray, contacts: np.ndarray) -> tuple[list[np.ndarray], list[bool]]:
        """Foot targets (2 x (3,)) from the predicted feet (2, 3) and the contacts (2,); advances
        nothing (apply() records the state)."""
        feet = [tuple(p) for p in np.asarray(predicted_feet, dtype=np.float64).tolist()]
        out, active = self._targets(feet, np.asarray(contacts, dtype=np.float64).tolist())
        return [np.array(t) for t in out], active

    def _targets(self, feet: list[tuple], contacts: list[float]) -> tuple[list[tuple], list[bool]]:
        out, active = [], []
        blend, keep, reach = self.blend, 1.0 - self.blend, self.max_correction
        for i in range(2):
            px, py, pz = feet[i]
            planted = contacts[i] > self.confidence
            prev = self._prev_foot[i]
            if planted and self._in_contact[i] and prev is not None:
                target = (keep * prev[0] + blend * px, keep * prev[1] + blend * py, keep * prev[2] + blend * pz)
                (dx, dy, dz), n = _unit((target[0] - px, target[1] - py, target[2] - pz))
                if n > reach:  # bounded: the lock slides with the network's foot
                    target = (px + dx * reach, py + dy * reach, pz + dz * reach)
                out.append(target)
                active.append(True)
            elif planted:
                out.append(feet[i])  # onset: lock where the network put it
                active.append(False)
            else:
                r = 1.0 - self.release
                gx, gy, gz = self._gap[i]
                gx, gy, gz = gx * r, gy * r, gz * r  # at most max_correction: it was a held gap
                if math.sqrt(gx * gx + gy * gy + gz * gz) < 1e-5:
                    gx, gy, gz = 0.0, 0.0, 0.0
                out.append((px + gx, py + gy, pz + gz))
                active.append(gx != 0.0 or gy != 0.0 or gz != 0.0)
        return out, active

    def apply(self, frame: Any) -> Any:
        """A new PoseFrame with the legs solved; `frame` is left untouched.

        Only the leg joints' rotations and positions change; the other positions are the frame's.
        """
        rotations, offsets, contacts, root = _checked_arrays(frame, self.skeleton.n_joints)
        l_rot, l_off, contacts = rotations.tolist(), offsets.tolist(), contacts.tolist()
        g_pos, g_rot = self._leg_fk(tuple(root.tolist()), l_off, l_rot)
        predicted = [g_pos[leg.foot] for leg in self.legs]
        targets, active = self._targets(predicted, contacts)

        rows, rots, joints, places = [], [], [], []  # what changes, set into copies at the end
        for i, leg in enumerate(self.legs):
            foot_out = predicted[i]
            if active[i]:
                a, b, c = g_pos[leg.upper], g_pos[leg.lower], g_pos[leg.foot]
                hip_rot, knee_rot = _two_bone_ik(a, b, c, g_rot[leg.upper], g_rot[leg.lower], targets[i],
                                                        self._pole(g_pos, g_rot, leg, l_off))
                rows += [leg.upper, leg.lower, leg.foot]
                # the foot keeps its global rotation
                rots += [quat_mul_floats(quat_inv_floats(g_rot[self._parents[leg.upper]]), hip_rot),
                         quat_mul_floats(quat_inv_floats(hip_rot), knee_rot),
                         quat_mul_floats(quat_inv_floats(knee_rot), g_rot[leg.foot])]
                knee = _add(a, quat_apply_floats(hip_rot, l_off[leg.lower]))
                foot_out = _add(knee, quat_apply_floats(knee_rot, l_off[leg.foot]))
                joints += [leg.upper, leg.lower, leg.foot]
                places += [a, knee, foot_out]
                if leg.toes is not None:
                    joints.append(leg.toes)
                    places.append(_add(foot_out, quat_apply_floats(g_rot[leg.foot], l_off[leg.toes])))
            self._gap[i] = _sub(foot_out, predicted[i])
            self._prev_foot[i] = foot_out
            self._in_contact[i] = contacts[i] > self.confidence
        new_rot = rotations.copy()
        new_pos = np.array(frame.positions, dtype=np.float64)
        if rows:
            new_rot[rows] = rots
            new_pos[joints] = places
        return dataclasses.replace(frame, rotations=new_rot, positions=new_pos)

    def _leg_fk(self, root: tuple, offsets: list, rotations: list) -> tuple[dict, dict]:
        """Global positions and rotations (tuples) of the legs and their ancestors only (a dict per joint)."""
        g_pos: dict[int, tuple] = {}
        g_rot: dict[int, tuple] = {}
        for j in self._chain:
            p = self._parents[j]
            local = root if j == self._hips else offsets[j]
            if p < 0:
                g_pos[j], g_rot[j] = tuple(local), tuple(rotations[j])
            else:
                g_pos[j] = _add(g_pos[p], quat_apply_floats(g_rot[p], local))
                g_rot[j] = quat_mul_floats(g_rot[p], rotations[j])
        return g_pos, g_rot

    def _pole(self, g_pos: dict, g_rot: dict, leg: LegChain, offsets: list) -> tuple:
        """Where the knee points now; for a straight leg, the way the toes point."""
        a, b, c = g_pos[leg.upper], g_pos[leg.lower], g_pos[leg.foot]
        foot_line = _unit(_sub(c, a))[0]
        ba = _sub(b, a)
        k = _dot(ba, foot_line)
        bend = (ba[0] - k * foot_line[0], ba[1] - k * foot_line[1], ba[2] - k * foot_line[2])
        thigh = _unit(ba)[1]
        if _unit(bend)[1] > 0.01 * thigh:
            return b
        forward = quat_apply_floats(g_rot[leg.foot], offsets[leg.toes]) if leg.toes is not None else (0.0, 0.0, 1.0)
        u = _unit(forward)[0]
        return (b[0] + u[0] * thigh, b[1] + u[1] * thigh, b[2] + u[2] * thigh)


def leg_reach(skeleton: Skeleton, offsets: np.ndarray | None = None, side: str = "L") -> float:
    """Total length (m) of one leg's two bones, hip to ankle (offsets default to the skeleton's)."""
    offsets = skeleton.offsets if offsets is None else np.asarray(offsets)
    leg = LegChain.from_skeleton(skeleton, side)
    return float(np.linalg.norm(offsets[leg.lower]) + np.linalg.norm(offsets[leg.foot]))
