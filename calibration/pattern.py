"""A sensor's scan pattern, told by its profile or read off its empty-room frames, and the live
calibration's choice of background model for it.

The live server (``Calibrator.fit``, ``POST .../calibration/background``) does not always know
what is plugged in. A driver may say it (the ingest's ``?profile=NAME``, docs/protocol.md); when
it does not, the frames themselves tell enough:

- **spacing** of a fixed pattern: for every return, its nearest neighbour within 30 degrees of
  the azimuth line and within 30 degrees of the elevation line (in the tangent plane, azimuth
  scaled by cos elevation), among its ``NEIGHBOURS`` nearest returns; the medians of those two
  gaps are the azimuth and elevation spacing (a VLP-16: 0.2 degrees along a ring, 2 across them,
  as its profile says). A non-repeating pattern's gaps differ along and across its sweeps, so its
  spacing is sqrt(field of view / returns a frame), the profile's definition
  (``coverage_spacing_deg``: 1.045 degrees for the simulated Mid-360, whose profile says 1.031).
- **repeating**: whether a frame's directions come back in the next one. A fixed pattern (a beam
  grid, rings, a depth camera's pixels) fires along the same rays every frame, so nearly every
  return of one frame has a return of the next within a tenth of the spacing (99 % of the
  simulated ML-X, VLP-16 and D455's, the rest dropouts); a rosette's rarely does (1 %). A real
  spinning sensor whose columns drift from turn to turn reads as non-repeating: finer bins and
  the 3D check against the room, which is what such a pattern needs.
- **on the grid**: whether the returns lie on the beam centres of the calibration's
  ``SensorSpec`` (the ML-X): what the per-beam background needs.

``choose_background`` turns a requested kind (``auto``, ``beam``, ``voxel``, ``spherical``) into a
model: ``auto`` is the per-beam model for a fixed grid that matches the spec, spherical bins
otherwise, sized by ``calibration.spherical.for_pattern`` from the profile or the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from calibration.errors import CalibrationError
from calibration.frames import finite_rows, frames_list
from model.sensor import SensorSpec

NEIGHBOURS = 48  # enough to reach the next ring of a pattern 10x denser along its rings (VLP-16)
SECTOR = np.tan(np.radians(30.0))  # a neighbour within 30 degrees of the azimuth (elevation) line
MAX_SAMPLE = 20_000  # returns of a frame the spacing is measured on (a depth frame has 100,000)
REPEAT_TOLERANCE = 0.1  # of the spacing: a return of the next frame this near is the same ray
REPEAT_FRACTION = 0.5  # of a frame's returns back in the next frame: a fixed pattern
GRID_TOLERANCE = 0.1  # of a beam's width: a return this near a beam centre is on the grid
GRID_FRACTION = 0.9  # of the returns on the grid: the sensor is that grid
CHECK_FRAMES = 4  # frames the repeat and grid checks read (a depth camera's frame is 100,000 returns)


@dataclass(frozen=True)
class EstimatedPattern:
    """A scan pattern read off empty-room frames: what ``for_pattern`` and ``segment_parameters``
    read of a ``formats.profiles.SensorProfile`` (spacing, time variation, minimum range)."""

    az_spacing_deg: float
    el_spacing_deg: float
    time_varying: bool
    min_range: float = 0.1
    name: str = "estimated"

    @property
    def pattern(self) -> str:
        return "non-repeating" if self.time_varying else "fixed"

    def angular_spacing_deg(self) -> tuple[float, float]:
        return self.az_spacing_deg, self.el_spacing_deg


def _angles_deg(s_points: np.ndarray, min_range: float) -> np.ndarray:
    """(M, 2) azimuth, elevation (degrees) of the measured returns of (N, 3) points."""
    p = np.asarray(s_points, dtype=np.float64)
    p = p[finite_rows(p)]
    r = np.linalg.norm(p, axis=1)
    p, r = p[r > min_range], r[r > min_range]
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0)))
    return np.stack([az, el], axis=1)


def _unit(angles_deg: np.ndarray) -> np.ndarray:
    az, el = np.radians(angles_deg[:, 0]), np.radians(angles_deg[:, 1])
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def frame_spacing_deg(s_points: np.ndarray, *, min_range: float = 0.1, seed: int = 0) -> tuple[float, float]:
    """Median (azimuth, elevation) gap in degrees between neighbouring returns of one frame (N, 3).

    See the module docstring. Raises CalibrationError when the frame has too few returns or no
    neighbours along one of the two directions.
    """
    angles = _angles_deg(s_points, min_range)  # (M, 2)
    if len(angles) < 16:
        raise CalibrationError(f"a frame of {len(angles)} returns is too few to measure the scan pattern")
    tree = cKDTree(_unit(angles))
    query = angles
    if len(angles) > MAX_SAMPLE:
        query = angles[np.random.default_rng(seed).choice(len(angles), MAX_SAMPLE, replace=False)]
    k = min(NEIGHBOURS + 1, len(angles))
    _, index = tree.query(_unit(query), k=k)  # (Q, k), the first is the return itself
    d = angles[index[:, 1:]] - query[:, None, :]  # (Q, k-1, 2)
    d_az = (d[..., 0] + 180.0) % 360.0 - 180.0
    d_el = d[..., 1]
    u = np.abs(d_az) * np.cos(np.radians(query[:, 1:2]))  # tangent-plane azimuth gap
    v = np.abs(d_el)
    gaps = []
    for along, across, gap in ((u, v, np.abs(d_az)), (v, u, v)):
        inside = (across <= SECTOR * along) & (along > 1e-9)
        # the nearest neighbour in the sector (neighbours come nearest first)
        first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
        found = first >= 0
        if found.mean() < 0.25:
            raise CalibrationError("the frame's returns have no neighbours along both azimuth and elevation: "
                                   "cannot measure its scan pattern")
        rows = np.flatnonzero(found)
        gaps.append(float(np.median(gap[rows, first[rows]])))
    return gaps[0], gaps[1]


def repeats(frames, spacing_deg: float, *, min_range: float = 0.1) -> bool:
    """Whether consecutive frames fire along the same rays (see the module docstring)."""
    frames = frames_list(frames)[:CHECK_FRAMES]
    if len(frames) < 2:
        return True  # one frame cannot tell; a fixed pattern is the cautious reading of it
    tolerance = np.radians(REPEAT_TOLERANCE * spacing_deg)
    fractions = []
    for a, b in zip(frames[:-1], frames[1:], strict=False):
        ua, ub = _unit(_angles_deg(a, min_range)), _unit(_angles_deg(b, min_range))
        if not len(ua) or not len(ub):
            continue
        distance, _ = cKDTree(ua).query(ub, k=1, distance_upper_bound=2 * tolerance)
        fractions.append(float(np.mean(distance <= tolerance)))
    return not fractions or float(np.median(fractions)) >= REPEAT_FRACTION


def coverage_spacing_deg(frames, cell_deg: float, *, min_range: float = 0.1) -> float:
    """The spacing of a non-repeating pattern: the side of the patch of view each return of a frame
    has to itself, sqrt(field of view / returns a frame), the field of view (square degrees of
    azimuth x elevation, as ``SensorProfile.angular_spacing_deg`` counts it) being the
    ``cell_deg`` cells any of the frames hit."""
    angles = [_angles_deg(f, min_range) for f in frames_list(frames)]
    cells = np.unique(np.floor(np.concatenate(angles) / cell_deg).astype(np.int64), axis=0)
    returns = float(np.mean([len(a) for a in angles]))
    return float(np.sqrt(len(cells) * cell_deg**2 / max(returns, 1.0)))


def estimate_pattern(frames, *, min_range: float = 0.1) -> EstimatedPattern:
    """The scan pattern of empty-room frames (each (N, 3) sensor points).

    A fixed pattern: the neighbour gaps of the frame with the most returns (``frame_spacing_deg``).
    A non-repeating one, whose gaps along and across its sweeps differ from frame to frame and
    from place to place: ``coverage_spacing_deg`` on cells of the larger gap (twice that for one
    frame, whose cells would otherwise be left empty by chance), the same in both directions.
    """
    frames = frames_list(frames)
    counts = [int(finite_rows(f).sum()) for f in frames]
    az, el = frame_spacing_deg(frames[int(np.argmax(counts))], min_range=min_range)
    if repeats(frames, min(az, el), min_range=min_range):
        return EstimatedPattern(az, el, time_varying=False, min_range=min_range)
    cell = max(az, el) * (2.0 if len(frames) == 1 else 1.0)
    s = coverage_spacing_deg(frames, cell, min_range=min_range)
    return EstimatedPattern(s, s, time_varying=True, min_range=min_range)


def on_grid(frames, spec: SensorSpec) -> bool:
    """Whether the frames' returns lie on the beam centres of ``spec`` (the per-beam model's grid)."""
    directions = spec.beam_directions()
    width = np.radians(min(spec.h_fov_deg / spec.cols, spec.v_fov_deg / spec.rows))
    on = total = 0
    for f in frames_list(frames)[:CHECK_FRAMES]:
        p = f[finite_rows(f)]
        r = np.linalg.norm(p, axis=1)
        p, r = p[r > spec.min_range], r[r > spec.min_range]
        beam = spec.beam_index(p)
        inside = beam >= 0
        cos = np.einsum("ij,ij->i", p[inside] / r[inside, None], directions[beam[inside]])
        on += int((np.arccos(np.clip(cos, -1.0, 1.0)) <= GRID_TOLERANCE * width).sum())
        total += len(p)
    return total > 0 and on >= GRID_FRACTION * total
