"""An empty-room background for any scan pattern: range per spherical bin, not per beam.

``BeamBackground`` needs a beam to come back in the same direction every frame. A Livox
Mid-360 never fires the same direction twice, a spinning sensor's columns drift with its motor,
and a depth camera's pixels are not on a regular azimuth/elevation grid. ``SphericalBackground``
learns the room from the directions the empty frames happened to sample: the sphere around the
sensor is cut into bins of ``az_bin_deg`` x ``el_bin_deg``, and each bin keeps

- ``range``: the ``quantile`` (near the minimum) of the empty-room ranges that fell in it,
- ``spread``: a robust noise estimate, ``(median - q10) / 1.2816`` (Gaussian q10 is 1.28 sigma
  below the median). In a bin crossed by a slanted surface (the floor far away) it also holds
  the surface's range change across the bin, which makes the bin as cautious as it must be.

A return in bin b at range r is foreground when it is clearly nearer than the room there:

    r < range[b] - (margin + slope * range[b] + spread_k * spread[b]).

A bin the empty frames never sampled (between the sweeps of a sparse non-repeating pattern, or
between a depth camera's pixels where they fall off the azimuth/elevation grid) borrows the
nearest cut among its ``neighbourhood`` bins around it. A bin with no room anywhere in its
neighbourhood (an open door, the sky) has no background, and any return in it is foreground, as
with a beam that never returned. A sampled bin keeps its own cut: the neighbourhood's minimum
everywhere would cost recall at the feet and the silhouette's edges (docs/results/choices.md).

A non-repeating pattern has one more failure: a new direction that lands on the near side of a
depth edge (a table's rim, a coat stand) in a bin whose samples all came from the wall behind.
For those patterns (``room_radius`` > 0) a candidate must also be away from the empty room in 3D:
farther than ``room_radius + room_slope * r`` from every empty-room return (kept on a
``room_voxel`` grid, queried with a KD-tree for the few hundred candidates only). That check
also takes the floor's grazing returns, and costs the feet nothing the floor cut does not.

The room kept for that check is bounded, whatever the number of empty frames: one point per
``room_voxel`` cell (the mean of the returns in it, not whichever came first), at most
``MAX_ROOM_POINTS`` of them (past that the cell grows until they fit, and ``room_voxel`` records
the cell used; the 3D check's radius stays), and
serialised rounded to 0.1 mm (``ROOM_DECIMALS``; a float32's shortest text is not what JSON
writes), so the calibration document stays under the server's PUT limit however long the
capture (docs/calibration.md).

Bins should be about one ray apart for a fixed pattern (each ray keeps its own bin) and a little
finer than a frame's spacing for a non-repeating one (the empty frames together fill them):
``for_pattern`` picks them from a profile. The table covers only the rows and columns the empty
room sampled (the field of view), so it stays small. Serialises to a flat dict of arrays.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from calibration.errors import CalibrationError
from calibration.frames import as_points, check_keys, finite_rows, frames_list
from model.angles import atan2

BIN_FACTOR = 0.75
MAX_ROOM_POINTS = 250_000  # about 6.5 MB of calibration document (26 bytes a point)
ROOM_DECIMALS = 4  # the room's points are serialised rounded to 0.1 mm (a short decimal in JSON)
Q10_SIGMAS = 1.2816  # a Gaussian's 10 % quantile is this many standard deviations below its median


class SphericalBackground:
    """Range background in azimuth x elevation bins of the sensor frame (see the module docstring)."""

    def __init__(
        self,
        *,
        az_bin_deg: float = 0.5,
        el_bin_deg: float = 0.5,
        margin: float = 0.03,
        slope: float = 0.005,
        spread_k: float = 2.0,
        quantile: float = 0.1,
        neighbourhood: int = 1,
        min_range: float = 0.1,
        room_radius: float = 0.0,
        room_slope: float = 0.0,
        room_voxel: float = 0.03,
    ):
        for name, v, lo, hi in (("az_bin_deg", az_bin_deg, 0.01, 10.0), ("el_bin_deg", el_bin_deg, 0.01, 10.0),
                                ("quantile", quantile, 0.0, 0.5), ("margin", margin, 0.0, 1.0),
                                ("slope", slope, 0.0, 0.2), ("spread_k", spread_k, 0.0, 10.0),
                                ("room_radius", room_radius, 0.0, 1.0), ("room_slope", room_slope, 0.0, 0.2),
                                ("room_voxel", room_voxel, 0.001, 0.5)):
            if not (np.isfinite(v) and lo <= v <= hi):
                raise CalibrationError(f"spherical background {name} must be in [{lo}, {hi}], got {v!r}")
        if int(neighbourhood) != neighbourhood or not 0 <= neighbourhood <= 5:
            raise CalibrationError(f"spherical background neighbourhood must be an integer 0-5, got {neighbourhood!r}")
        self.az_bin_deg = float(az_bin_deg)
        self.el_bin_deg = float(el_bin_deg)
        self.margin = float(margin)
        self.slope = float(slope)
        self.spread_k = float(spread_k)
        self.quantile = float(quantile)
        self.neighbourhood = int(neighbourhood)
        self.min_range = float(min_range)
        self.room_radius = float(room_radius)
        self.room_slope = float(room_slope)
        self.room_voxel = float(room_voxel)
        self.room_points: np.ndarray | None = None  # (M, 3) float32, the room on a voxel grid
        self._tree = None
        self.n_az = int(np.ceil(360.0 / self.az_bin_deg - 1e-9))
        self.n_el = int(np.ceil(180.0 / self.el_bin_deg - 1e-9))
        self.range: np.ndarray | None = None  # (H, W) float32 over the window, inf where never hit
        self.spread: np.ndarray | None = None  # (H, W) float32
        self.window: tuple[int, int] | None = None  # (first elevation row, first azimuth column)
        self._threshold: np.ndarray | None = None  # (H, W) the foreground cut per bin

    @property
    def fitted(self) -> bool:
        return self.range is not None

    # ---- bins -------------------------------------------------------------------------------

    def _bins(self, s_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(elevation row (N,), azimuth column (N,), range (N,)) of finite points (N, 3)."""
        p = s_points.astype(np.float64)
        r = np.sqrt(np.einsum("ij,ij->i", p, p))
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-12), -1.0, 1.0))
        col = np.floor((np.degrees(az) + 180.0) / self.az_bin_deg).astype(np.int64) % self.n_az
        row = np.clip(np.floor((np.degrees(el) + 90.0) / self.el_bin_deg).astype(np.int64), 0, self.n_el - 1)
        return row, col, r

    def fit(self, frames) -> SphericalBackground:
        """Fit on a list of empty frames, each (N, 3) sensor-frame points."""
        frames = frames_list(frames)
        merged = np.concatenate([f[finite_rows(f)] for f in frames], axis=0)
        row, col, r = self._bins(merged)
        keep = r > self.min_range
        row, col, r = row[keep], col[keep], r[keep]
        if not len(r):
            raise CalibrationError("background frames have no returns beyond the sensor's minimum range")
        r0, r1 = int(row.min()), int(row.max()) + 1
        if np.unique(col).size > 0.9 * self.n_az:  # a 360-degree sensor: every column, wrapping
            c0, c1 = 0, self.n_az
        else:  # a bounded view never straddles the back (azimuth +-180)
            c0, c1 = int(col.min()), int(col.max()) + 1
        H, W = r1 - r0, c1 - c0
        flat = (row - r0) * W + (col - c0)
        order = np.lexsort((r, flat))  # by bin, then range within the bin
        flat, r = flat[order], r[order]
        starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
        counts = np.diff(np.r_[starts, len(flat)])
        q_low = r[starts + np.floor(self.quantile * (counts - 1)).astype(np.int64)]
        q10 = r[starts + np.floor(0.1 * (counts - 1)).astype(np.int64)]
        median = r[starts + (counts - 1) // 2]
        rng = np.full(H * W, np.inf)
        spread = np.zeros(H * W)
        rng[flat[starts]] = q_low
        spread[flat[starts]] = (median - q10) / Q10_SIGMAS
        self.range = rng.reshape(H, W).astype(np.float32)
        self.spread = spread.reshape(H, W).astype(np.float32)
        self.window = (r0, c0)
        if self.room_radius > 0:
            room = merged[np.einsum("ij,ij->i", merged, merged) > self.min_range**2].astype(np.float64)
            self.room_voxel, points = voxel_means(room, self.room_voxel, MAX_ROOM_POINTS)
            self._set_room(np.round(points, ROOM_DECIMALS).astype(np.float32))  # as to_arrays writes it
        self._update_threshold()
        return self

    def _set_room(self, points: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self.room_points = points
        self._tree = cKDTree(points.astype(np.float64)) if len(points) else None

    def _update_threshold(self) -> None:
        bg = self.range.astype(np.float64)
        with np.errstate(invalid="ignore"):
            cut = bg - (self.margin + self.slope * bg + self.spread_k * self.spread)
        cut = np.where(np.isfinite(bg), cut, np.inf)
        if self.neighbourhood:
            size = 2 * self.neighbourhood + 1
            wraps = cut.shape[1] == self.n_az
            near = ndimage.minimum_filter(cut, size=size, mode=("constant", "wrap" if wraps else "constant"),
                                          cval=np.inf)
            cut = np.where(np.isfinite(cut), cut, near)  # only bins the empty room never sampled borrow
        self._threshold = cut
        # The per-frame test compares squared ranges (no square root per return): cut^2 where the
        # cut is positive, -1 (never foreground) where it is not, inf where there is no room.
        with np.errstate(invalid="ignore"):
            self._cut2 = np.where(cut > 0, np.square(cut), -1.0).astype(np.float32)

    def foreground_mask(self, s_points: np.ndarray) -> np.ndarray:
        """(N,) bool: which returns (N, 3) are clearly nearer than the room. Non-finite rows are False.

        float32 throughout and squared ranges: a depth camera's frame is 50,000-100,000 returns,
        and this is the one step that touches all of them (``foreground_mask_naive`` is the
        float64 reference the tests hold it to).
        """
        if not self.fitted:
            raise CalibrationError("SphericalBackground.foreground_mask called before fit")
        p = np.asarray(s_points, dtype=np.float32)
        if p.ndim != 2 or p.shape[1] != 3:
            raise CalibrationError(f"frame has shape {p.shape}, expected (N, 3) points")
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        H, W = self._cut2.shape
        k = np.float32(180.0 / np.pi)
        with np.errstate(invalid="ignore", over="ignore"):
            h2 = x * x + y * y
            r2 = h2 + z * z
            # NaN rows compare False; (0, 0, 0) and too-near returns are not measurements
            ok = (r2 > np.float32(self.min_range**2)) & (r2 < np.float32(np.inf))
            # bins in float32 (exact integers below 2^24) and gathers without masks: a masked
            # gather or integer modulo per return cost as much as the two angles
            # (model.angles.atan2: a quarter of numpy's arctan2's cost, within 3.1e-7 rad)
            col = np.floor((atan2(y, x) * k + np.float32(180.0)) * np.float32(1.0 / self.az_bin_deg))
            # the azimuth wraps: +pi is the first column's, and float32's -pi (a hair below -pi) the last's
            col += ((col < 0) * np.float32(self.n_az)) - ((col >= self.n_az) * np.float32(self.n_az))
            col -= np.float32(self.window[1])
            row = np.floor((atan2(z, np.sqrt(h2)) * k + np.float32(90.0)) * np.float32(1.0 / self.el_bin_deg))
            row -= np.float32(self.window[0])
            inside = ok & (row >= 0) & (row < H) & (col >= 0) & (col < W)
            flat = row * np.float32(W) + col
        outside = ~inside
        flat[outside] = 0
        cut2 = self._cut2.ravel().take(flat.astype(np.int32))
        # Outside the window the empty room had no returns at all: no background there.
        cut2[outside] = np.inf
        return self._away_from_room(p, ok & (r2 < cut2))

    def _away_from_room(self, p: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Clear the candidates within room_radius + room_slope * r of an empty-room return."""
        if self._tree is None or not mask.any():
            return mask
        index = np.flatnonzero(mask)
        q = p[index].astype(np.float64)
        radius = self.room_radius + self.room_slope * np.linalg.norm(q, axis=1)
        distance, _ = self._tree.query(q, k=1, distance_upper_bound=float(radius.max()))
        mask[index] = distance > radius
        return mask

    def foreground_mask_naive(self, s_points: np.ndarray) -> np.ndarray:
        """``foreground_mask`` in float64, one obvious step at a time (the tests' reference)."""
        if not self.fitted:
            raise CalibrationError("SphericalBackground.foreground_mask called before fit")
        s_points = as_points(s_points, "frame")
        ok = finite_rows(s_points)
        mask = np.zeros(len(s_points), dtype=bool)
        if not ok.any():
            return mask
        row, col, r = self._bins(s_points[ok])
        H, W = self._threshold.shape
        row, col = row - self.window[0], col - self.window[1]
        inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
        cut = np.full(len(r), np.inf)
        cut[inside] = self._threshold[row[inside], col[inside]]
        mask[ok] = (r > self.min_range) & (r < cut)
        if self.room_points is not None and len(self.room_points):
            index = np.flatnonzero(mask)
            room = self.room_points.astype(np.float64)
            for chunk in np.array_split(index, max(1, len(index) // 32)):  # against every room point
                q = s_points[chunk]
                radius = self.room_radius + self.room_slope * np.linalg.norm(q, axis=1)
                nearest = np.sqrt(((q[:, None, :] - room[None]) ** 2).sum(axis=2)).min(axis=1)
                mask[chunk[nearest <= radius]] = False
        return mask

    # ---- persistence ------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        if not self.fitted:
            raise CalibrationError("SphericalBackground.to_arrays called before fit")
        return {
            "kind": np.array("spherical"),
            "range": self.range,
            "spread": self.spread,
            "window": np.array(self.window, dtype=np.int64),
            "params": np.array([self.az_bin_deg, self.el_bin_deg, self.margin, self.slope, self.spread_k,
                                self.quantile, self.neighbourhood, self.min_range, self.room_radius,
                                self.room_slope, self.room_voxel]),
            "room_points": (np.zeros((0, 3)) if self.room_points is None
                            else np.round(self.room_points.astype(np.float64), ROOM_DECIMALS)),
        }

    @classmethod
    def from_arrays(cls, arrays: dict) -> SphericalBackground:
        check_keys(arrays, ("range", "spread", "window", "params", "room_points"), "spherical background")
        params = np.asarray(arrays["params"], dtype=np.float64)
        if params.shape != (11,):
            raise CalibrationError(f"spherical background params have shape {params.shape}, expected (11,)")
        bg = cls(az_bin_deg=params[0], el_bin_deg=params[1], margin=params[2], slope=params[3],
                 spread_k=params[4], quantile=params[5], neighbourhood=int(params[6]), min_range=params[7],
                 room_radius=params[8], room_slope=params[9], room_voxel=params[10])
        room = np.asarray(arrays["room_points"], dtype=np.float32).reshape(-1, 3)
        if not np.isfinite(room).all():
            raise CalibrationError("spherical background room_points are not all finite")
        rng = np.asarray(arrays["range"], dtype=np.float32)
        spread = np.asarray(arrays["spread"], dtype=np.float32)
        window = np.asarray(arrays["window"], dtype=np.int64)
        if rng.ndim != 2 or spread.shape != rng.shape or window.shape != (2,):
            raise CalibrationError(f"spherical background arrays have shapes range {rng.shape}, spread "
                                   f"{spread.shape}, window {window.shape}; expected (H, W), (H, W), (2,)")
        r0, c0 = (int(v) for v in window)
        if r0 < 0 or c0 < 0 or r0 + rng.shape[0] > bg.n_el or c0 + rng.shape[1] > bg.n_az:
            raise CalibrationError(f"spherical background window {window.tolist()} + {rng.shape} exceeds the "
                                   f"{bg.n_el} x {bg.n_az} bins")
        if np.isnan(rng).any() or (rng <= 0).any():
            raise CalibrationError("spherical background 'range' has NaN or non-positive entries")
        bg.range, bg.spread, bg.window = rng, spread, (r0, c0)
        if bg.room_radius > 0:
            bg._set_room(room)
        bg._update_threshold()
        return bg


def voxel_means(points: np.ndarray, voxel: float, max_points: int) -> tuple[float, np.ndarray]:
    """(voxel used, (M, 3) the mean of the points (N, 3) in each occupied cell), M <= ``max_points``:
    the cell grows by the square root of the excess (a room is surfaces: cells scale as 1 / voxel^2)
    until the means fit."""
    while True:
        keys = np.floor(points / voxel).astype(np.int64)
        _, cell, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        if len(counts) <= max_points:
            break
        voxel *= 1.05 * np.sqrt(len(counts) / max_points)
    cell = cell.ravel()
    means = np.stack([np.bincount(cell, weights=points[:, k]) for k in range(3)], axis=1) / counts[:, None]
    return float(voxel), means


def for_pattern(profile, **params) -> SphericalBackground:
    """An unfitted background with bins for a scan pattern (``formats.profiles.SensorProfile`` or any
    object with ``angular_spacing_deg()``, ``time_varying`` and ``min_range``).

    Fixed patterns: bins one ray apart. Non-repeating ones: three quarters of a frame's spacing,
    so ten empty frames put several samples in every bin, and the 3D check against the room
    (4 cm + 0.5 cm per metre of range).
    """
    az, el = profile.angular_spacing_deg()
    if profile.time_varying:
        az, el = BIN_FACTOR * az, BIN_FACTOR * el
        params.setdefault("room_radius", 0.04)
        params.setdefault("room_slope", 0.005)
        # a bin's spread here also holds the surface's range change across it (several
        # directions), so one spread, not two, is the margin the 3D check leaves room for
        params.setdefault("spread_k", 1.0)
    params.setdefault("min_range", profile.min_range)
    return SphericalBackground(az_bin_deg=max(az, 0.05), el_bin_deg=max(el, 0.05), **params)
