"""A non-learned baseline: fit a scaled, standing default skeleton to the person's points.

What the learned model has to beat. Same interface as `model.runtime.PoseEstimator`
(`skeleton`, `reset()`, `step(sampled (N, 3), valid (N,)) -> PoseFrame`), causal, numpy only
(PoseFrame is the runtime's record). Per frame:

- size: the cloud's top is the 98th percentile of the point heights; the stature is the median
  of the tops seen so far; the skeleton is scaled uniformly so that its standing Head joint plus
  HEAD_TOP matches it.
- pelvis: horizontally, the median of the torso band's points (45-80 % of the stature), pushed
  away from the sensor by BODY_HALF_DEPTH x scale, since a single LiDAR sees only the near
  surface; vertically, the scaled standing pelvis height, raised with the cloud's top when it is
  above the stature (jumps) and lowered by half the amount it is below (crouches, bows).
- heading: the direction of travel when the smoothed pelvis moves faster than WALK_SPEED,
  otherwise held; at the start, facing the sensor. Walking backwards or sideways fools it.
- pose: a fixed standing pose facing +z turned to the heading: `neutral_rotations` (a T-pose,
  arms down) by default, or e.g. `mean_pose` of the training clips.
- feet: the points under FOOT_BAND of the stature go to the nearer tracked foot (within
  FOOT_GATE); a foot with MIN_FOOT_POINTS or more gets its ankle over their (smoothed) median at
  its standing height plus their lift, reached with the two-bone leg IK; its contact probability
  is the smaller of two ramps, on its speed (PLANT_SPEED) and on its lowest points' height
  (PLANT_LIFT). An unseen foot holds its last place while that is within HOLD_REACH of its
  standing place, else stands where the pose puts it; its probability is UNSEEN_BESIDE_SEEN or
  UNSEEN_CONTACT.

A frame without enough valid points repeats the previous output (or the standing pose at the
sensor's foot). docs/evaluation.md has the numbers it scores.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from model.ik import LegChain, two_bone_ik
from model.kinematics import forward_kinematics
from model.pose import PoseFrame, local_translations
from model.rotations import quat_apply, quat_from_axis_angle, quat_inv, quat_mul
from model.skeleton import Skeleton, bandai_skeleton, tpose_rotations

HEAD_TOP = 0.16  # m above the Head joint of the highest return a sensor near chest height sees (forehead)
BODY_HALF_DEPTH = 0.14  # m from the visible surface's median to the pelvis joint, default body
ARMS_DOWN_DEG = 75.0
WALK_SPEED = 0.4  # m/s of the smoothed pelvis before the heading follows it
FOOT_BAND = 0.2  # of the stature: points below it are feet and shins
FOOT_GATE = 0.35  # m: low points farther than this from both tracked feet are ignored
PLANT_SPEED = (0.3, 0.7)  # m/s: a tracked foot's contact probability is 1 below, 0 above, linear between
PLANT_LIFT = (0.10, 0.16)  # m: the same ramp on the height of its lowest returns (10th percentile)
HOLD_REACH = 0.45  # m (default body): a hidden foot stays where it was while this near its standing place
UNSEEN_CONTACT = 0.75  # neither foot among the low points (both occluded, or a jump)
UNSEEN_BESIDE_SEEN = 0.4  # one foot seen, the other not: lifted out of the band, or hidden behind
MIN_FOOT_POINTS = 3
MIN_POINTS = 10


def neutral_rotations(skeleton: Skeleton) -> np.ndarray:
    """(J, 4) local rotations: the T-pose facing +z with both upper arms turned ARMS_DOWN_DEG down."""
    l_rot = tpose_rotations(skeleton)
    _, g_rot = forward_kinematics(skeleton.parents, skeleton.offsets, l_rot)
    for side, sign in (("L", -1.0), ("R", 1.0)):  # left arm along +x turns down by -angle about z
        j = skeleton.index(f"UpperArm_{side}")
        turn = quat_from_axis_angle(np.array([0.0, 0.0, sign * np.radians(ARMS_DOWN_DEG)]))
        l_rot[j] = quat_mul(quat_inv(g_rot[skeleton.parents[j]]), quat_mul(turn, g_rot[j]))
    return l_rot


def facing_yaw(skeleton: Skeleton, pelvis_rotations: np.ndarray) -> np.ndarray:
    """(..., 4) global pelvis rotations -> (...,) yaw (radians about +y) of the way they face;
    0 is +z, the T-pose's facing."""
    q_t = tpose_rotations(skeleton)[skeleton.index("Hips")]
    forward = quat_apply(quat_mul(pelvis_rotations, quat_inv(q_t)), np.array([0.0, 0.0, 1.0]))
    return np.arctan2(forward[..., 0], forward[..., 2])


def mean_pose(rotations: np.ndarray | list[np.ndarray], skeleton: Skeleton | None = None) -> np.ndarray:
    """The average pose (J, 4) of motions (F, J, 4) local rotations (or a list of them), facing +z.

    Each frame's pelvis is turned to face +z first; then each joint's quaternions are put in one
    hemisphere and averaged (the normalised mean: a fine average for rotations this clustered).
    A fixed pose, not a model: it is what a non-learned fit has to assume about the joints no
    point cloud pins down, in the same rotation conventions as the data.
    """
    skeleton = skeleton if skeleton is not None else bandai_skeleton()
    rot = np.concatenate([np.asarray(r, dtype=np.float64) for r in rotations]) if isinstance(rotations, list) \
        else np.asarray(rotations, dtype=np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (skeleton.n_joints, 4):
        raise ValueError(f"mean_pose: rotations shape {rot.shape}, need (F, {skeleton.n_joints}, 4)")
    rot = rot.copy()
    hips = skeleton.index("Hips")
    yaw = facing_yaw(skeleton, rot[:, hips])  # joint_Root is the identity: the local is global
    rot[:, hips] = quat_mul(quat_from_axis_angle(-yaw[:, None] * np.array([0.0, 1.0, 0.0])), rot[:, hips])
    ref = rot[0]
    rot = np.where(np.sum(rot * ref, axis=-1, keepdims=True) < 0, -rot, rot)
    m = rot.mean(axis=0)
    return m / np.linalg.norm(m, axis=-1, keepdims=True)


def _yaw_quat(yaw: float) -> np.ndarray:
    return quat_from_axis_angle(np.array([0.0, yaw, 0.0]))


class PointFitBaseline:
    """Fits the scaled default skeleton to each frame's points (see the module docstring).

    skeleton: the body to scale (default: Bandai). pose: (J, 4) local rotations of the standing
    pose, facing +z (default `neutral_rotations`; `mean_pose` of the training clips is fairer to
    the rotation metrics, which compare conventions too). sensor_xz: the sensor's horizontal
    position in the world (the calibrated world has it at the origin). fps: the frame rate.
    """

    def __init__(self, skeleton: Skeleton | None = None, *, pose: np.ndarray | None = None,
                 sensor_xz: tuple[float, float] = (0.0, 0.0), fps: float = 20.0):
        self.skeleton = skeleton if skeleton is not None else bandai_skeleton()
        sk = self.skeleton
        self.pose = neutral_rotations(sk) if pose is None else np.asarray(pose, dtype=np.float64)
        if self.pose.shape != (sk.n_joints, 4) or not np.all(np.isfinite(self.pose)):
            raise ValueError(f"pose: need finite ({sk.n_joints}, 4) local rotations, got shape {self.pose.shape}")
        self.pose = self.pose / np.linalg.norm(self.pose, axis=-1, keepdims=True)
        self.sensor_xz = np.asarray(sensor_xz, dtype=np.float64)
        self.fps = float(fps)
        self.hips = sk.index("Hips")
        self.head = sk.index("Head")
        self.legs = (LegChain.from_skeleton(sk, "L"), LegChain.from_skeleton(sk, "R"))
        # Standing on the floor: the ankles at their T-pose height (the skeleton's rest has the
        # pelvis at its Hips offset over a flat floor).
        t_pos, _ = forward_kinematics(sk.parents, sk.offsets, tpose_rotations(sk))
        self.ankle_height = float(np.mean([t_pos[leg.foot, 1] for leg in self.legs]))
        p_pos, _ = forward_kinematics(sk.parents, local_translations(np.zeros(3), self.pose, sk.offsets,
                                                                     root="origin"), self.pose)
        self.hips_height = self.ankle_height - float(np.mean([p_pos[leg.foot, 1] for leg in self.legs]))
        self.stature0 = self.hips_height + float(p_pos[self.head, 1]) + HEAD_TOP
        self.reset()

    def reset(self) -> None:
        self._tops: deque[float] = deque(maxlen=400)
        self._yaw: float | None = None
        self._centre: np.ndarray | None = None  # (2,) pelvis x, z
        self._velocity = np.zeros(2)
        self._feet: np.ndarray | None = None  # (2, 2) tracked foot x, z (left, right)
        self._last: PoseFrame | None = None

    # ------------------------------------------------------------------------------------------

    def step(self, sampled: np.ndarray, valid: np.ndarray) -> PoseFrame:
        """sampled (N, 3) world, valid (N,) -> PoseFrame of this frame."""
        sampled = np.asarray(sampled, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        if sampled.ndim != 2 or sampled.shape[1] != 3 or valid.shape != (len(sampled),):
            raise ValueError(f"step: need sampled (N, 3) and valid (N,), got {sampled.shape} and {valid.shape}")
        pts = sampled[valid]
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < MIN_POINTS:
            return self._repeat()

        top = float(np.percentile(pts[:, 1], 98))
        self._tops.append(top)
        stature = float(np.median(np.asarray(self._tops)))
        scale = stature / self.stature0

        band = pts[(pts[:, 1] > 0.45 * stature) & (pts[:, 1] < 0.8 * stature)]
        centre = np.median((band if len(band) >= MIN_POINTS else pts)[:, [0, 2]], axis=0)
        centre = centre + self._away(centre) * BODY_HALF_DEPTH * scale
        self._track(centre)

        rise = top - stature
        root = np.array([self._centre[0], scale * self.hips_height + (rise if rise > 0 else 0.5 * rise),
                         self._centre[1]])
        rot = self.pose.copy()
        rot[self.hips] = quat_mul(_yaw_quat(self._yaw), self.pose[self.hips])
        offsets = self.skeleton.offsets * scale
        contacts = self._fit_feet(pts, root, rot, offsets, stature, scale)

        positions, _ = forward_kinematics(self.skeleton.parents,
                                          local_translations(root, rot, offsets, root="origin"), rot)
        self._last = PoseFrame(root_position=root, rotations=rot, offsets=offsets, contacts=contacts,
                               positions=positions)
        return self._last

    # ------------------------------------------------------------------------------------------

    def _away(self, xz: np.ndarray) -> np.ndarray:
        d = xz - self.sensor_xz
        n = np.linalg.norm(d)
        return d / n if n > 1e-6 else np.zeros(2)

    def _track(self, centre: np.ndarray) -> None:
        if self._centre is None:
            self._centre = centre
            to_sensor = -self._away(centre)
            self._yaw = float(np.arctan2(to_sensor[0], to_sensor[1])) if np.any(to_sensor) else 0.0
            return
        v = (centre - self._centre) * self.fps
        self._velocity = 0.7 * self._velocity + 0.3 * v  # about a quarter-second window
        self._centre = centre
        if np.linalg.norm(self._velocity) > WALK_SPEED:
            target = float(np.arctan2(self._velocity[0], self._velocity[1]))  # yaw 0 faces +z
            delta = (target - self._yaw + np.pi) % (2 * np.pi) - np.pi
            self._yaw = float(self._yaw + 0.3 * delta)

    def _fit_feet(self, pts, root, rot, offsets, stature, scale) -> np.ndarray:
        """Track both feet in the low points, reach them with leg IK (rot changes in place);
        returns the contact probabilities (2,)."""
        sk = self.skeleton
        g_pos, g_rot = forward_kinematics(sk.parents, local_translations(root, rot, offsets, root="origin"), rot)
        standing = np.stack([g_pos[leg.foot, [0, 2]] for leg in self.legs])  # (2, 2) under the hips
        prev = standing if self._feet is None else self._feet
        low = pts[pts[:, 1] < FOOT_BAND * stature]
        d = np.linalg.norm(low[:, None, [0, 2]] - prev[None], axis=-1)  # (n, 2)
        near = d.argmin(axis=1)
        keep = d.min(axis=1) < FOOT_GATE
        contacts = np.full(2, UNSEEN_CONTACT)
        seen = np.zeros(2, bool)
        feet = standing.copy()
        forward = quat_apply(_yaw_quat(self._yaw), np.array([0.0, 0.0, 1.0]))
        for i, leg in enumerate(self.legs):
            mine = low[keep & (near == i)]
            if len(mine) >= MIN_FOOT_POINTS:
                xz = np.median(mine[:, [0, 2]], axis=0)
                xz = xz + self._away(xz) * 0.3 * BODY_HALF_DEPTH * scale  # a shin is thinner than a torso
                lowest = float(np.percentile(mine[:, 1], 10))
                if self._feet is not None:  # smoothed: a median of a few points wobbles by a cm or two
                    xz = 0.5 * prev[i] + 0.5 * xz
                speed = float(np.linalg.norm(xz - prev[i])) * self.fps if self._feet is not None else 0.0
                contacts[i] = min(_ramp(speed, PLANT_SPEED), _ramp(lowest, PLANT_LIFT))
                seen[i] = True
                lift = max(0.0, lowest - PLANT_LIFT[0])
            elif self._feet is not None and np.linalg.norm(prev[i] - standing[i]) < HOLD_REACH * scale:
                xz, lift = prev[i], 0.0  # hidden: most likely still where it was
            else:
                continue
            feet[i] = xz
            target = np.array([xz[0], self.ankle_height * scale + lift, xz[1]])
            a, b, c = g_pos[leg.upper], g_pos[leg.lower], g_pos[leg.foot]
            hip_rot, knee_rot = two_bone_ik(a, b, c, g_rot[leg.upper], g_rot[leg.lower], target,
                                            b + forward * np.linalg.norm(b - a))
            rot[leg.upper] = quat_mul(quat_inv(g_rot[sk.parents[leg.upper]]), hip_rot)
            rot[leg.lower] = quat_mul(quat_inv(hip_rot), knee_rot)
            rot[leg.foot] = quat_mul(quat_inv(knee_rot), g_rot[leg.foot])  # the foot keeps its attitude
        self._feet = feet
        if seen.sum() == 1:
            contacts[~seen] = UNSEEN_BESIDE_SEEN
        return contacts

    def _repeat(self) -> PoseFrame:
        if self._last is None:
            sk = self.skeleton
            root = np.array([self.sensor_xz[0], self.hips_height, self.sensor_xz[1]])
            positions, _ = forward_kinematics(sk.parents, local_translations(root, self.pose, sk.offsets,
                                                                             root="origin"), self.pose)
            return PoseFrame(root_position=root, rotations=self.pose.copy(), offsets=sk.offsets.copy(),
                             contacts=np.full(2, UNSEEN_CONTACT), positions=positions)
        last = self._last
        return PoseFrame(root_position=last.root_position.copy(), rotations=last.rotations.copy(),
                         offsets=last.offsets.copy(), contacts=last.contacts.copy(),
                         positions=last.positions.copy())


def _ramp(x: float, lo_hi: tuple[float, float]) -> float:
    """1 at or below lo, 0 at or above hi, linear between."""
    lo, hi = lo_hi
    return float(np.clip((hi - x) / (hi - lo), 0.0, 1.0))
