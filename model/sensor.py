"""The solid-state LiDAR's beam grid, shared by the simulator and the per-beam background model.

The paper's sensor (SOSLAB ML-X): 20 Hz, 120° horizontal × 35° vertical field of view, a grid of
56 rows × 192 columns of beams. Beam centres are uniformly spaced in azimuth and elevation; beam
(row, col) points at

    azimuth   = ((col + 0.5) / W - 0.5) * h_fov      (positive to the sensor's left, +y)
    elevation = (0.5 - (row + 0.5) / H) * v_fov      (row 0 is the top row, positive up, +z)

in the sensor frame (x forward, y left, z up; ROS REP 103). A solid-state sensor keeps this grid
from frame to frame, so a return's beam can be recovered from its direction alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

import model.records as records
from model.angles import atan2


@dataclass(frozen=True)
class SensorSpec:
    h_fov_deg: float = 120.0
    v_fov_deg: float = 35.0
    rows: int = 56
    cols: int = 192
    rate_hz: float = 20.0
    max_range: float = 12.0
    min_range: float = 0.1

    @property
    def n_beams(self) -> int:
        return self.rows * self.cols

    def beam_angles(self) -> tuple[np.ndarray, np.ndarray]:
        """Azimuth (W,) and elevation (H,) of the beam centres, radians."""
        az = ((np.arange(self.cols) + 0.5) / self.cols - 0.5) * np.radians(self.h_fov_deg)
        el = (0.5 - (np.arange(self.rows) + 0.5) / self.rows) * np.radians(self.v_fov_deg)
        return az, el

    def beam_directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, (H*W, 3), row-major (index = row * W + col)."""
        az, el = self.beam_angles()
        g_el, g_az = np.meshgrid(el, az, indexing="ij")  # (H, W)
        d = np.stack(
            [np.cos(g_el) * np.cos(g_az), np.cos(g_el) * np.sin(g_az), np.sin(g_el)], axis=-1
        )
        return d.reshape(-1, 3)

    def beam_index(self, s_points: np.ndarray) -> np.ndarray:
        """Beam index (N,) int64 of each return (N, 3) in the sensor frame; -1 outside the grid."""
        # float32 is ample (a beam is 0.6 degrees wide) and halves the cost on a live frame.
        # model.angles.atan2: a quarter of numpy's arctan2's cost, within 3.1e-7 rad of it.
        s_points = np.asarray(s_points, dtype=np.float32).reshape(-1, 3)
        x, y, z = s_points[:, 0], s_points[:, 1], s_points[:, 2]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            az = atan2(y, x)
            el = atan2(z, np.sqrt(x * x + y * y))
            col = np.floor((az * np.float32(1 / np.radians(self.h_fov_deg)) + np.float32(0.5)) * np.float32(self.cols))
            row = np.floor((np.float32(0.5) - el * np.float32(1 / np.radians(self.v_fov_deg))) * np.float32(self.rows))
            ok = (col >= 0) & (col < self.cols) & (row >= 0) & (row < self.rows)  # NaN compares False
            # row * cols + col is exact in float32 (below 2^24); gathering and assigning through the
            # mask instead (index[ok] = row[ok] ...) was measured to cost more than the rest together
            flat = row * np.float32(self.cols) + col
        flat[~ok] = -1
        return flat.astype(np.int64)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> SensorSpec:
        return records.from_json(cls, text)
