"""Bounded work per frame: which returns of a dense frame the segmenter examines.

The network takes 256 points of the person whatever the sensor, so a denser sensor must not cost
more per frame. A depth camera's or a 128-ring LiDAR's frame holds ten times the ML-X's returns,
and the world transform and the background test cost per return (the figures:
docs/results/choices.md). So a frame of more than ``max_returns`` returns is examined in two
passes, both deterministic and spatially even:

1. **coarse**: every k-th return, ``k = ceil(N / max_returns)`` (``stride``). Frames come in ray
   order (a fixed pattern's drivers send rows or rings in turn; a rosette its firing order), so a
   stride over the array is a stride over the rays: every ring or image row, every k-th column.
   The background test, the floor cut and the clustering run on these only, and find the person.
2. **around the person** (``wedge_normals``, ``in_wedge``): while a person is followed, the
   returns inside the wedge of directions from the sensor that held them last frame, grown by
   ``roi_pad``: two world-vertical sides between their azimuths, and a floor and a ceiling,
   planes through the sensor tilted to their lowest and highest point along their mean
   direction (half-space tests, one dot product a plane and a return, no trigonometry). Every
   k2-th of them go through the same steps as the stride's: at most ``roi_returns``, and after
   the first frame only as many as should give about ``person_returns`` of the person's
   (``Segmenter._next_wedge_budget``): a near person can fill much of the
   wedge, and the clustering's cost grows with the person's returns, not the network's 256. A
   360-degree sensor spends nearly all its rays on the room, so its stride leaves few returns on
   a person; the wedge gives back most of the rest. While following, the stride
   itself thins to ``follow_returns`` (it only watches the rest of the room for someone new), each
   person followed has their own wedge, and the stride's candidates outside every wedge seed their
   gaps (at most ``roi_returns``), so someone new is found as on a frame that follows no one.
   On the frame a person is found with fewer than the network's 256 points, its own wedge's
   returns nearer than the room, above the floor and inside its box (grown by ``roi_pad``) join
   it.

When no person is being followed (the first frame, or after a loss), the stride's candidates
also seed the returns between them and their stride neighbours (at most ``roi_returns``: a far
person on a 360-degree sensor is a dozen stride returns, too few to be a plausible cluster alone).
So at most ``follow_returns + roi_returns`` returns reach the transform and the background test
on a frame that follows the person, ``max_returns + 2 * roi_returns`` on one that looks for them,
and all N only a dot product a plane. Returns the segmenter did not examine are in neither the
person nor the background: ``Segmentation.examined`` lists the ones it did, and precision and
recall are counted over those (docs/sensor-profiles.md).
"""

from __future__ import annotations

import numpy as np


def stride(n: int, max_returns: int) -> int:
    """The coarse stride k for a frame of ``n`` returns: 1 (every return) when ``max_returns`` is 0
    or the frame is no larger; else the smallest k with ceil(n / k) <= max_returns."""
    if max_returns <= 0 or n <= max_returns:
        return 1
    return -(-n // max_returns)


def wedge_normals(g_points: np.ndarray, g_origin: np.ndarray, pad: float) -> np.ndarray | None:
    """The normals (K, 3), K = 2-4, of the wedge with apex at the sensor ``g_origin`` (3,) that
    holds every world point of ``g_points`` (M, 3) with ``pad`` metres to spare; None when the
    points surround the sensor (no wedge under 180 degrees).

    Rows 0 and 1 are world-horizontal: the vertical sides, between the azimuths of the points.
    Rows 2 and 3, when the points are all in front of the sensor along their mean direction c,
    bound the wedge below and above: planes through the sensor that contain the horizontal
    direction across c, tilted to the lowest and highest point seen along c (a depth camera's
    column of pixels or a ring sensor's rings above the head and in front of the feet are
    examined for nothing). A point w is inside when ``normals @ (w - g_origin) >= 0`` for every
    row (``in_wedge``).
    """
    origin = np.asarray(g_origin, dtype=np.float32)
    dx = np.asarray(g_points[:, 0], dtype=np.float32) - origin[0]  # (M,) world x, y, z from the sensor
    dy = np.asarray(g_points[:, 1], dtype=np.float32) - origin[1]
    dz = np.asarray(g_points[:, 2], dtype=np.float32) - origin[2]
    if not len(dx):
        return None
    reach = np.sqrt(dx * dx + dz * dz)
    if reach.min() <= pad:
        return None
    cx, cz = float(dx.sum()) / len(dx), float(dz.sum()) / len(dz)  # the mean (np.mean's overhead is 10 µs)
    centre = float(np.arctan2(cz, cx))
    # each point's azimuth relative to the centre's, in (-pi, pi]: the angle of (d . c, c x d)
    rel = np.arctan2(cx * dz - cz * dx, cx * dx + cz * dz)  # (M,) float32
    margin = np.arcsin(np.minimum(pad / reach, 1.0))  # (M,) the pad seen from the sensor
    a1, a2 = centre + float((rel - margin).min()), centre + float((rel + margin).max())
    if a2 - a1 >= np.pi:
        return None
    # In the x-z plane u is counter-clockwise of direction a1 when cross(d(a1), u) >= 0, and
    # clockwise of a2 when cross(u, d(a2)) >= 0; cross(a, b) = a_x b_z - a_z b_x.
    normals = [[-np.sin(a1), 0.0, np.cos(a1)], [np.sin(a2), 0.0, -np.cos(a2)]]
    cos_c, sin_c = np.cos(centre), np.sin(centre)
    along = dx * np.float32(cos_c) + dz * np.float32(sin_c)  # (M,) t: distance along c
    if along.min() > pad:
        # a point's tilt about the axis across c is atan2(height, t); the pad seen from the sensor
        # in that plane is arcsin(pad / |(t, height)|)
        tilt = np.arctan2(dy, along)
        spare = np.arcsin(np.minimum(pad / np.sqrt(along * along + dy * dy), 1.0))
        # both within (-pi/2, pi/2): with t > pad, arcsin(pad / |(t, h)|) < pi/2 - |atan2(h, t)|
        lo, hi = float((tilt - spare).min()), float((tilt + spare).max())
        normals.append([-np.sin(lo) * cos_c, np.cos(lo), -np.sin(lo) * sin_c])  # above: h cos(lo) - t sin(lo) >= 0
        normals.append([np.sin(hi) * cos_c, -np.cos(hi), np.sin(hi) * sin_c])  # below: t sin(hi) - h cos(hi) >= 0
    return np.array(normals)


def in_wedge(s_points: np.ndarray, s_normals: np.ndarray) -> np.ndarray:
    """(N,) bool: returns ``s_points`` (N, 3, sensor frame) inside the wedge whose normals
    ``s_normals`` (K, 3) are in the sensor frame too (the wedge's apex is the sensor). One
    matrix-vector product a row; NaN rows are outside."""
    p = np.asarray(s_points, dtype=np.float32)
    n = np.asarray(s_normals, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        inside = p @ n[0] >= 0
        for row in n[1:]:
            inside &= p @ row >= 0
    return inside


def in_wedge_naive(s_points: np.ndarray, R_world_sensor: np.ndarray, g_points: np.ndarray,
                   g_origin: np.ndarray, pad: float) -> np.ndarray:
    """The tests' reference for ``wedge_normals`` + ``in_wedge``: each return's world azimuth
    about the sensor against the padded azimuths of the points, and its tilt along their mean
    direction against their padded tilts, in float64, one step at a time."""
    w = np.asarray(s_points, dtype=np.float64) @ np.asarray(R_world_sensor, dtype=np.float64).T  # (N, 3) w - origin
    g = g_points.astype(np.float64) - np.asarray(g_origin, dtype=np.float64)
    d = g[:, [0, 2]]
    centre = np.arctan2(d[:, 1].mean(), d[:, 0].mean())
    rel = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - centre)))
    margin = np.arcsin(np.clip(pad / np.hypot(d[:, 0], d[:, 1]), 0.0, 1.0))
    lo, hi = float((rel - margin).min()), float((rel + margin).max())
    with np.errstate(invalid="ignore"):
        az = np.angle(np.exp(1j * (np.arctan2(w[:, 2], w[:, 0]) - centre)))
        inside = np.isfinite(w).all(axis=1) & (az >= lo) & (az <= hi)
    along = d[:, 0] * np.cos(centre) + d[:, 1] * np.sin(centre)
    if along.min() > pad:
        tilt = np.arctan2(g[:, 1], along)
        spare = np.arcsin(np.clip(pad / np.hypot(along, g[:, 1]), 0.0, 1.0))
        t_lo, t_hi = float((tilt - spare).min()), float((tilt + spare).max())
        w_along = w[:, 0] * np.cos(centre) + w[:, 2] * np.sin(centre)
        with np.errstate(invalid="ignore"):
            # behind the sensor (w_along <= 0) the planes' sides are not tilts; the azimuth test
            # above has those out already for a wedge under 180 degrees about the centre
            w_tilt = np.arctan2(w[:, 1], w_along)
            inside &= (w_tilt >= t_lo) & (w_tilt <= t_hi)
    return inside
