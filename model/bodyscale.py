"""Body scale from the observed cloud: the network's skeleton and pelvis height sized to the person.

Out of its training bodies the network keeps the actors' proportions: for a tall performer it
streams a short skeleton with the pelvis too low, for a small one the reverse. The points
say how tall the person is, so each frame compares the top of the person's cloud (the 98th
percentile of the valid points' heights above the floor) with the top of the predicted body (the
higher of the head joint + `HEAD_TOP` and the hands + `HAND_TOP`, in the same pose, so a bow or
raised arms count on both sides). The scale is the running median of that ratio over the take
(`window` frames; divided by `top_ratio`, the ratio measured on the actors' own bodies, where the
true scale is 1), clamped to `limits`. The pose is scaled about the floor under the pelvis: bone
offsets and the pelvis height times s, rotations and contacts untouched, so the feet stay on the
floor and the avatar's proportions follow the person. It was chosen on validation sides only;
what it gains on other bodies and costs on the actors' own: docs/results/choices.md.

See `model.kinematics` for frames and units (world y up, floor at y = 0).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque

import numpy as np

from model.pose import PoseFrame
from model.skeleton import Skeleton

HEAD_TOP = 0.16  # m from the Head joint to the top of the head a LiDAR sees
HAND_TOP = 0.08  # m from the Hand joint to the fingertips


class BodyScale:
    """Causal per-frame body scaling (see the module docstring): ``apply(pose, sampled, valid)``."""

    def __init__(self, skeleton: Skeleton, *, window: int = 400, min_points: int = 50, top_ratio: float = 0.97,
                 limits: tuple[float, float] = (0.75, 1.35)) -> None:
        if window < 1 or min_points < 1:
            raise ValueError(f"BodyScale: window and min_points must be >= 1, got {window}, {min_points}")
        if not (0.0 < limits[0] <= 1.0 <= limits[1]) or not np.isfinite(top_ratio) or top_ratio <= 0:
            raise ValueError(f"BodyScale: limits must bracket 1 and top_ratio be positive, got {limits}, {top_ratio}")
        self.skeleton = skeleton
        self.head = skeleton.index("Head")
        self.hands = (skeleton.index("Hand_L"), skeleton.index("Hand_R"))
        self.min_points = int(min_points)
        self.top_ratio = float(top_ratio)
        self.limits = (float(limits[0]), float(limits[1]))
        self._ratios = RunningMedian(int(window))
        self.scale = 1.0

    lengths: np.ndarray | None = None  # (J,) calibrated bone lengths, m (see `calibrate`)

    def reset(self) -> None:
        """The person was lost: forget the ratios seen (a calibration stays until `calibrate(None)`)."""
        self._ratios.clear()
        self.scale = 1.0

    def calibrate(self, lengths: np.ndarray | None) -> None:
        """Fix the performer's bone lengths (J,) metres (a performer calibration, e.g.
        `sim.performer_fit`), or None to go back to the running scale. While set, every pose
        streams with these lengths (`with_lengths`) instead of the scaled network skeleton."""
        if lengths is None:
            self.lengths = None
            return
        lengths = np.asarray(lengths, dtype=np.float64)
        if lengths.shape != (self.skeleton.n_joints,) or not np.all(np.isfinite(lengths)) \
                or np.any(lengths[2:] <= 0) or np.any(lengths[2:] > 1.0):
            raise ValueError(f"BodyScale.calibrate: need {self.skeleton.n_joints} finite bone lengths in (0, 1] m "
                             f"(root and pelvis entries ignored), got shape {lengths.shape}")
        self.lengths = lengths.copy()

    def observe(self, pose: PoseFrame, sampled: np.ndarray, valid: np.ndarray) -> float:
        """Update the running scale with one frame's cloud (sampled (N, 3) world, valid (N,)); the scale."""
        valid = np.asarray(valid, dtype=bool)
        heights = np.asarray(sampled)[valid, 1]
        if len(heights) >= self.min_points:
            top = percentile_98(heights)
            pos = pose.positions
            pred_top = max(float(pos[self.head, 1]) + HEAD_TOP, float(pos[self.hands[0], 1]) + HAND_TOP,
                           float(pos[self.hands[1], 1]) + HAND_TOP)
            if pred_top > 0.3 and math.isfinite(top):
                self._ratios.append(top / pred_top / self.top_ratio)
        if self._ratios:
            self.scale = min(max(self._ratios.median(), self.limits[0]), self.limits[1])
        return self.scale

    def apply(self, pose: PoseFrame, sampled: np.ndarray, valid: np.ndarray) -> PoseFrame:
        """The pose scaled by the running scale (observing this frame first); `pose` is untouched."""
        s = self.observe(pose, sampled, valid)
        if self.lengths is not None:
            return with_lengths(pose, self.lengths, self.skeleton)
        if s == 1.0:
            return pose
        return scale_pose(pose, s)


def percentile_98(a: np.ndarray) -> float:
    """``np.percentile(a, 98)`` (linear interpolation) of a 1-D array: one partition, without
    numpy's general-purpose set-up, which is most of the time on a few hundred heights. NaN if
    `a` holds one."""
    a = np.asarray(a)
    n = len(a)
    if a.ndim != 1 or n == 0:
        raise ValueError(f"percentile_98: need a non-empty 1-D array, got shape {a.shape}")
    virtual = (n - 1) * 0.98
    lo = math.floor(virtual)
    hi = min(lo + 1, n - 1)
    part = np.partition(a, (lo, hi, n - 1))  # the last: where a NaN sorts
    if np.isnan(part[-1]):
        return math.nan
    below, above = float(part[lo]), float(part[hi])
    return below + (above - below) * (virtual - lo)


class RunningMedian:
    """The median of the last `window` values: a deque for their order, a sorted list for the
    median (one bisection in, one out), the value ``np.median`` gives over the same values."""

    def __init__(self, window: int) -> None:
        self._order: deque[float] = deque(maxlen=window)
        self._sorted: list[float] = []

    def __len__(self) -> int:
        return len(self._order)

    def clear(self) -> None:
        self._order.clear()
        self._sorted.clear()

    def append(self, value: float) -> None:
        value = float(value)
        if len(self._order) == self._order.maxlen:
            del self._sorted[bisect.bisect_left(self._sorted, self._order[0])]
        self._order.append(value)
        bisect.insort(self._sorted, value)

    def median(self) -> float:
        s, n = self._sorted, len(self._sorted)
        return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def scale_pose(pose: PoseFrame, s: float) -> PoseFrame:
    """The pose of a body s times the size, on the same floor: offsets and pelvis height times s."""
    root = np.array(pose.root_position, dtype=np.float64)
    root_s = root.copy()
    root_s[1] *= s
    positions = np.array(pose.positions, dtype=np.float64)
    scaled = root_s + s * (positions - root)  # (J, 3): every joint below the pelvis, rigidly
    scaled[0] = positions[0]  # joint_Root keeps its place (the pose's root form decides it)
    return dataclasses.replace(pose, root_position=root_s, offsets=np.asarray(pose.offsets) * s, positions=scaled)


_LEG_CHAINS = (("UpperLeg_L", "LowerLeg_L", "Foot_L"), ("UpperLeg_R", "LowerLeg_R", "Foot_R"))


def with_lengths(pose: PoseFrame, lengths: np.ndarray, skeleton: Skeleton) -> PoseFrame:
    """The pose on bones of the given lengths (J,): each offset keeps its direction, the pelvis
    height scales by the ratio of the new legs (hip to ankle) to the old, about the floor, so the
    feet stay on it; rotations and contacts untouched."""
    from model.kinematics import forward_kinematics
    from model.pose import local_translations

    offsets = np.array(pose.offsets, dtype=np.float64)
    norms = np.linalg.norm(offsets, axis=1)
    new = offsets.copy()
    bones = slice(2, None)
    new[bones] = offsets[bones] / np.maximum(norms[bones, None], 1e-9) * np.asarray(lengths)[bones, None]
    legs_old = np.mean([sum(norms[skeleton.index(n)] for n in chain[1:]) for chain in _LEG_CHAINS])
    legs_new = np.mean([sum(lengths[skeleton.index(n)] for n in chain[1:]) for chain in _LEG_CHAINS])
    root = np.array(pose.root_position, dtype=np.float64)
    root[1] *= legs_new / max(legs_old, 1e-9)
    rot = np.asarray(pose.rotations, dtype=np.float64)
    positions, _ = forward_kinematics(skeleton.parents, local_translations(root, rot, new, root="origin"), rot)
    positions[0] = np.asarray(pose.positions)[0]  # joint_Root keeps its place (the pose's root form decides it)
    return dataclasses.replace(pose, root_position=root, offsets=new, positions=positions)
