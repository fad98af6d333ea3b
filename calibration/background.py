"""Empty-room background models, in the sensor frame (the sensor does not move once mounted).

``BeamBackground`` is for solid-state sensors, whose beams keep their grid from frame to frame: each
beam remembers how far the room is along it, and a return is foreground when it is clearly nearer.
``VoxelBackground`` is for unordered clouds (spinning sensors, replays without a grid): the room is a
voxel-downsampled point set and a return is foreground when it is far from all of it.

In both, the margin grows with range, ``margin = margin + slope * range``, because range noise and
beam footprint grow with distance. Both serialise to a flat dict of numpy arrays (``to_arrays`` /
``from_arrays``) for the calibration store.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from calibration.errors import CalibrationError
from calibration.frames import as_points, check_keys, finite_rows, frames_list, squared_ranges
from model.sensor import SensorSpec


class BeamBackground:
    """Per-beam range background for a fixed beam grid.

    From F empty frames, each beam keeps ``range`` (the ``quantile`` of its returns, near the
    minimum so an edge beam that flips between a table and the wall behind keeps the table) and
    ``spread`` (1.4826 × the median absolute deviation, its noise). A return on beam b at range r is
    foreground when

        r < range[b] - (margin + slope * range[b] + spread_k * spread[b]).

    A beam that never returned in the empty room (an open door, a dark or far surface) has no
    background: any return on it is foreground. Returns whose direction falls outside the grid, or
    nearer than the sensor's ``min_range`` (the (0, 0, 0) of a missing return), are never foreground.
    """

    def __init__(
        self,
        spec: SensorSpec | None = None,
        *,
        margin: float = 0.03,
        slope: float = 0.005,
        spread_k: float = 2.0,
        quantile: float = 0.1,
    ):
        self.spec = SensorSpec() if spec is None else spec
        self.margin = float(margin)
        self.slope = float(slope)
        self.spread_k = float(spread_k)
        self.quantile = float(quantile)
        self.range: np.ndarray | None = None  # (B,) float32, inf where never hit
        self.spread: np.ndarray | None = None  # (B,) float32
        self.hit_fraction: np.ndarray | None = None  # (B,) float32
        self._threshold: np.ndarray | None = None  # (B,) the foreground cut per beam

    @property
    def fitted(self) -> bool:
        return self.range is not None

    def fit(self, frames) -> BeamBackground:
        """Fit on a list of empty frames, each (N, 3) sensor-frame points."""
        frames = frames_list(frames)
        n_beams = self.spec.n_beams
        ranges = np.full((len(frames), n_beams), np.inf)  # (F, B)
        for f, s_points in enumerate(frames):
            s_points = s_points[finite_rows(s_points)]
            beam = self.spec.beam_index(s_points)
            inside = beam >= 0
            # Two returns on one beam (never from a clean grid) keep the nearer one.
            np.minimum.at(ranges[f], beam[inside], np.linalg.norm(s_points[inside], axis=1))
        hit = np.isfinite(ranges)
        if not hit.any():
            raise CalibrationError(
                f"background frames have no returns inside the {self.spec.rows}x{self.spec.cols} "
                "beam grid"
            )
        ranges = np.where(hit, ranges, np.nan)
        any_hit = hit.any(axis=0)
        bg = np.full(n_beams, np.inf)
        spread = np.zeros(n_beams)
        with np.errstate(all="ignore"):
            bg[any_hit] = np.nanquantile(ranges[:, any_hit], self.quantile, axis=0)
            median = np.nanmedian(ranges[:, any_hit], axis=0)
            spread[any_hit] = 1.4826 * np.nanmedian(np.abs(ranges[:, any_hit] - median), axis=0)
        self.range = bg.astype(np.float32)
        self.spread = spread.astype(np.float32)
        self.hit_fraction = hit.mean(axis=0).astype(np.float32)
        self._update_threshold()
        return self

    def _update_threshold(self) -> None:
        bg = self.range.astype(np.float64)
        with np.errstate(invalid="ignore"):
            threshold = bg - (self.margin + self.slope * bg + self.spread_k * self.spread)
        self._threshold = np.where(np.isfinite(bg), threshold, np.inf)

    def foreground_mask(self, s_points: np.ndarray, *, beam: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: which returns (N, 3) are nearer than the room. Non-finite rows are False.

        ``beam`` (N,) may pass precomputed beam indices.
        """
        if not self.fitted:
            raise CalibrationError("BeamBackground.foreground_mask called before fit")
        s_points = as_points(s_points, "frame")
        if beam is None:
            beam = self.spec.beam_index(s_points)
        inside = beam >= 0
        with np.errstate(invalid="ignore", over="ignore"):
            r = np.sqrt(squared_ranges(s_points))
            # NaN rows have no beam; (0, 0, 0) and other too-near returns are not measurements.
            return inside & (r > self.spec.min_range) & (r < self._threshold[np.where(inside, beam, 0)])

    def to_arrays(self) -> dict[str, np.ndarray]:
        if not self.fitted:
            raise CalibrationError("BeamBackground.to_arrays called before fit")
        return {
            "kind": np.array("beam"),
            "range": self.range,
            "spread": self.spread,
            "hit_fraction": self.hit_fraction,
            "params": np.array([self.margin, self.slope, self.spread_k, self.quantile]),
            "grid": np.array([self.spec.rows, self.spec.cols]),
        }

    @classmethod
    def from_arrays(cls, arrays: dict, spec: SensorSpec | None = None) -> BeamBackground:
        spec = SensorSpec() if spec is None else spec
        check_keys(arrays, ("range", "spread", "hit_fraction", "params", "grid"), "beam background")
        grid = np.asarray(arrays["grid"]).tolist()
        if grid != [spec.rows, spec.cols]:
            raise CalibrationError(
                f"beam background grid {grid} does not match the sensor's {spec.rows}x{spec.cols}"
            )
        params = np.asarray(arrays["params"], dtype=np.float64)
        if params.shape != (4,):
            raise CalibrationError(f"beam background params have shape {params.shape}, expected (4,)")
        bg = cls(spec, margin=params[0], slope=params[1], spread_k=params[2], quantile=params[3])
        for key in ("range", "spread", "hit_fraction"):
            value = np.asarray(arrays[key], dtype=np.float32)
            if value.shape != (spec.n_beams,):
                raise CalibrationError(
                    f"beam background {key!r} has shape {value.shape}, expected ({spec.n_beams},)"
                )
            setattr(bg, key, value)
        if np.isnan(bg.range).any() or (bg.range <= 0).any():
            raise CalibrationError("beam background 'range' has NaN or non-positive entries")
        bg._update_threshold()
        return bg


class VoxelBackground:
    """Occupancy background for unordered clouds.

    The empty frames are merged and voxel-downsampled (Open3D, ``voxel_size``); a return at range r
    is foreground when no background point lies within ``margin + slope * r`` of it. Queries use a
    SciPy KD-tree built once (Open3D's ``KDTreeFlann`` answers one point per Python call, which is
    far too slow per frame).
    """

    def __init__(self, *, voxel_size: float = 0.05, margin: float = 0.06, slope: float = 0.01):
        self.voxel_size = float(voxel_size)
        self.margin = float(margin)
        self.slope = float(slope)
        self.points: np.ndarray | None = None  # (M, 3) float32 sensor frame
        self._tree: cKDTree | None = None

    @property
    def fitted(self) -> bool:
        return self.points is not None

    def fit(self, frames) -> VoxelBackground:
        frames = frames_list(frames)
        merged = np.concatenate([f[finite_rows(f)] for f in frames], axis=0)
        if len(merged) == 0:
            raise CalibrationError("background frames have no finite returns")
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(merged))
        if self.voxel_size > 0:
            cloud = cloud.voxel_down_sample(self.voxel_size)
        self._set_points(np.asarray(cloud.points, dtype=np.float32))
        return self

    def _set_points(self, points: np.ndarray) -> None:
        self.points = points
        self._tree = cKDTree(points.astype(np.float64))

    def foreground_mask(self, s_points: np.ndarray) -> np.ndarray:
        """(N,) bool: which returns (N, 3) are away from the room. Non-finite rows are False."""
        if not self.fitted:
            raise CalibrationError("VoxelBackground.foreground_mask called before fit")
        s_points = as_points(s_points, "frame")
        ok = finite_rows(s_points)
        mask = np.zeros(len(s_points), dtype=bool)
        if not ok.any():
            return mask
        p = s_points[ok]
        r = np.linalg.norm(p, axis=1)
        radius = self.margin + self.slope * r
        distance, _ = self._tree.query(p, k=1, distance_upper_bound=float(radius.max()))
        mask[ok] = distance > radius
        return mask

    def to_arrays(self) -> dict[str, np.ndarray]:
        if not self.fitted:
            raise CalibrationError("VoxelBackground.to_arrays called before fit")
        return {
            "kind": np.array("voxel"),
            "points": self.points,
            "params": np.array([self.voxel_size, self.margin, self.slope]),
        }

    @classmethod
    def from_arrays(cls, arrays: dict) -> VoxelBackground:
        check_keys(arrays, ("points", "params"), "voxel background")
        params = np.asarray(arrays["params"], dtype=np.float64)
        if params.shape != (3,):
            raise CalibrationError(f"voxel background params have shape {params.shape}, expected (3,)")
        points = np.asarray(arrays["points"], dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise CalibrationError(f"voxel background points have shape {points.shape}, expected (M, 3)")
        if not np.isfinite(points).all():
            raise CalibrationError("voxel background points are not all finite")
        bg = cls(voxel_size=params[0], margin=params[1], slope=params[2])
        bg._set_points(points)
        return bg
