"""The virtual LiDAR as a live source: frames of a clip, looped, at the sensor's rate.

`VirtualLidar(motion, seed).frames()` yields (timestamp, s_points (N, 3) float32) forever (or
once through the clip with loop=False); timestamps are frame index / the sensor's rate (20 Hz for
the default ML-X, `profile=` for another sensor) and the caller paces
them. `scans()` yields the same frames with their foreground flags, beam indices and ground truth.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.bvh import Motion
from sim.session import Rig


@dataclass(frozen=True)
class SimFrame:
    """One streamed frame: index, timestamp (s), points (N, 3) float32 sensor frame, foreground (N,)
    bool, beam_index (N,) int32, clip_frame (None while the room is empty), gt_joint_positions
    (J, 3) world metres or None."""

    index: int
    timestamp: float
    points: np.ndarray
    foreground: np.ndarray
    beam_index: np.ndarray
    clip_frame: int | None
    gt_joint_positions: np.ndarray | None


class VirtualLidar:
    """A simulated sensor playing a clip: `frames()` for the server, `scans()` with ground truth.

    motion: a Motion or BVH path (None: the bundled demo clip). The first `empty_frames` frames
    show the empty room (for background calibration), then the clip plays, looping if `loop`.
    Other keyword arguments go to `sim.session.Rig` (body, sensor_height, distance, heading_deg,
    room, noise_std, dropout, ...).
    """

    def __init__(
        self,
        motion: Motion | str | Path | None = None,
        seed: int = 0,
        loop: bool = True,
        empty_frames: int = 0,
        **rig_options,
    ):
        if motion is None:
            from sim.assets import demo_clip_path

            motion = demo_clip_path()
        self.rig = Rig(motion, seed=seed, empty_frames=empty_frames, **rig_options)
        self.seed = seed
        self.loop = bool(loop)

    @property
    def spec(self):
        return self.rig.spec

    @property
    def rate_hz(self) -> float:
        return self.rig.spec.rate_hz

    @property
    def T_world_sensor(self) -> np.ndarray:
        """(4, 4) the sensor's pose in the clip's world (y up, metres)."""
        return self.rig.placement.mount.T_world_sensor()

    @property
    def floor_y(self) -> float:
        return self.rig.floor_y

    @property
    def n_frames(self) -> int | None:
        """Frames before the stream ends (None: it loops forever)."""
        return None if self.loop else self.rig.n_frames

    def scans(self) -> Iterator[SimFrame]:
        """Each frame with its flags and ground truth; every call starts over, reproducibly."""
        rig = self.rig
        rng = np.random.default_rng((self.seed, 1))
        E, Fc = rig.empty_frames, rig.n_clip_frames
        indices = itertools.count() if self.loop else range(E + Fc)
        for i in indices:
            k = i - E
            clip_frame = None if k < 0 else k % Fc
            scan = rig.scan_clip_frame(clip_frame, rng, i)
            yield SimFrame(
                i, i / rig.spec.rate_hz, scan.points, scan.foreground, scan.beam_index, clip_frame,
                None if clip_frame is None else rig.g_positions[clip_frame],
            )

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        """(timestamp s, points (N, 3) float32 in the sensor frame), one per sensor frame period."""
        for f in self.scans():
            yield f.timestamp, f.points
