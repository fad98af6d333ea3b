"""Causal pose smoothing: a One Euro filter (Casiez et al., CHI 2012) on every joint rotation and
on the root position.

A One Euro filter is a first-order low-pass whose cutoff rises with speed: still poses are
smoothed hard (low cutoff, `min_cutoff` Hz) and fast motion follows with little lag (cutoff
`min_cutoff + beta * speed`). Rotations are filtered on the sphere: the speed of a joint is the
angle between its new rotation and its last filtered one per second, and the filtered rotation
is a slerp towards the new one by the filter's alpha. Bone offsets (the body's dimensions, which
do not change during a take) get a fixed slow low-pass; contacts pass through. Positions are
recomputed by forward kinematics, so they stay consistent with the rotations.

It runs between the model and the foot-contact IK (`tracker.LiveTracker`), a fraction of a
millisecond a frame (`movin bench` times it), and adds no frame of latency: it never waits for a
future frame.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from model.kinematics import fk_positions_quats_floats, fk_tree
from model.pose import HIPS, PoseFrame
from model.rotations import quat_apply_floats
from model.skeleton import Skeleton


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray:
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt)


@dataclass(frozen=True)
class SmoothingConfig:
    min_cutoff: float = 2.0  # Hz: cutoff of a still joint
    beta: float = 0.3  # cutoff rise per unit of speed (rad/s for rotations, m/s for the root)
    root_min_cutoff: float = 2.0  # Hz: the root position's own filter (the pelvis moves faster
    root_beta: float = 10.0  # per m/s; a walking pelvis needs far more than the joints' rad/s)
    d_cutoff: float = 1.0  # Hz: cutoff of the speed estimate itself
    offsets_alpha: float = 0.1  # per-frame low-pass weight of a new frame's bone offsets
    rate_hz: float = 20.0

    def __post_init__(self) -> None:
        for name in ("min_cutoff", "root_min_cutoff", "d_cutoff", "rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"smoothing {name} must be a positive number, got {v!r}")
        for name in ("beta", "root_beta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"smoothing {name} must be a non-negative number, got {v!r}")
        if not (isinstance(self.offsets_alpha, (int, float)) and 0 < self.offsets_alpha <= 1):
            raise ValueError(f"smoothing offsets_alpha must be in (0, 1], got {self.offsets_alpha!r}")


class PoseSmoother:
    """`apply(frame) -> frame` for a stream of PoseFrames of one person; `reset()` between takes.

    The first frame after a reset passes unchanged; `frame` is never modified.
    """

    def __init__(self, skeleton: Skeleton, config: SmoothingConfig = SmoothingConfig()):
        self.skeleton = skeleton
        self.config = config
        self.dt = 1.0 / config.rate_hz
        self._a_d = float(_alpha(config.d_cutoff, self.dt))  # the speed estimates' fixed weight
        self._tree = fk_tree(skeleton.parents)
        self.reset()

    def reset(self) -> None:
        self._rot: np.ndarray | None = None  # (J, 4) last filtered rotations
        self._rot_speed: np.ndarray | None = None  # (J,) filtered angular speed, rad/s
        self._root: np.ndarray | None = None
        self._root_speed = 0.0
        self._offsets: np.ndarray | None = None

    def _take(self, frame: PoseFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The frame's (rotations, root position, offsets), float64 and checked; None for the first
        frame after a reset, which becomes the filter's state and passes through unchanged."""
        rot = np.asarray(frame.rotations, dtype=np.float64)
        root = np.asarray(frame.root_position, dtype=np.float64)
        offsets = np.asarray(frame.offsets, dtype=np.float64)
        if not (np.isfinite(rot).all() and np.isfinite(root).all() and np.isfinite(offsets).all()):
            raise ValueError("PoseSmoother: frame has non-finite rotations, root position or offsets")
        if self._rot is None:
            self._rot, self._root, self._offsets = rot.copy(), root.copy(), offsets.copy()
            self._rot_speed = np.zeros(len(rot))
            return None
        return rot, root, offsets

    def apply(self, frame: PoseFrame) -> PoseFrame:
        c, dt = self.config, self.dt
        taken = self._take(frame)
        if taken is None:
            return frame
        rot, root, offsets = taken
        # `quat_angle` and `quat_slerp` in one pass, sharing the angle between the last output
        # and the new rotation (the tests hold the result to theirs).
        prev = self._rot
        dot = np.sum(prev * rot, axis=-1)  # (J,)
        theta = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))  # half the angle from the last output
        speed = 2 * theta / dt
        self._rot_speed = self._rot_speed + self._a_d * (speed - self._rot_speed)
        t = _alpha(c.min_cutoff + c.beta * self._rot_speed, dt)  # (J,)
        sin_theta = np.sin(theta)
        near = sin_theta < 1e-6
        safe = np.where(near, 1.0, sin_theta)
        wa = np.where(near, 1 - t, np.sin((1 - t) * theta) / safe)
        wb = np.where(near, t, np.sin(t * theta) / safe)
        wb[dot < 0] *= -1.0  # the shorter arc: towards -rot
        q = wa[:, None] * prev + wb[:, None] * rot
        self._rot = q / np.linalg.norm(q, axis=-1, keepdims=True)
        r0, r1, r2 = root.tolist()
        p0, p1, p2 = self._root.tolist()
        d0, d1, d2 = r0 - p0, r1 - p1, r2 - p2
        root_speed = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / dt
        self._root_speed += self._a_d * (root_speed - self._root_speed)
        a_root = float(_alpha(c.root_min_cutoff + c.root_beta * self._root_speed, dt))
        self._root = self._root + a_root * (root - self._root)
        self._offsets = self._offsets + c.offsets_alpha * (offsets - self._offsets)
        return dataclasses.replace(
            frame, rotations=self._rot.copy(), root_position=self._root.copy(), offsets=self._offsets.copy(),
            positions=self._positions(),
        )

    def _positions(self) -> np.ndarray:
        """FK (J, 3) of the filtered pose, joint_Root on the floor (`local_translations`, floats)."""
        rotations = self._rot.tolist()
        l_trans = self._offsets.tolist()
        hx, hy, hz = quat_apply_floats(rotations[0], l_trans[HIPS])
        r0, r1, r2 = self._root.tolist()
        l_trans[0] = (r0 - hx, r1 - hy, r2 - hz)
        return np.array(fk_positions_quats_floats(self._tree, l_trans, rotations))
