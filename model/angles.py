"""``atan2`` in float32 for the per-frame path: the direction of every return, 20-30 times a second.

numpy's ``arctan2`` calls the C library once per element: 27 ns a return on this machine's core,
410 µs for a 15,000-return frame, and the beam index (azimuth and elevation) needs two of them;
with the background test that was a third of a dense sensor's segmentation. ``atan2`` here is a
dozen whole-array operations: the octant reduction ``a = min(|x|, |y|) / max(|x|, |y|)`` in
[0, 1], an odd polynomial in ``a`` for ``atan(a)`` (degree 15, its coefficients fitted minimax
on [0, 1] in float64), then the octant put back. Its error is at most 3.1e-7 rad (1.4e-5
degrees) against float64 ``arctan2``, about one float32 step at pi; a beam is 0.6 degrees wide
and a spherical bin 0.1-0.5.

``atan2_naive`` is the reference: numpy's ``arctan2`` in float64. Edge cases follow it where the
sensor can produce them: ``atan2(0, 0)`` is 0, a zero ``x`` gives +-pi/2, NaN in is NaN out (a
missing return stays invalid), two infinite coordinates give +-pi/4 or +-3pi/4. Coordinates
below float32's smallest normal number (1e-38 m) are not served.
"""

from __future__ import annotations

import numpy as np

# atan(a) ~= a * sum(C[k] * a^(2k)) on [0, 1]; max error 3.8e-8 in float64, 1.3e-7 in float32
_C = tuple(np.float32(c) for c in (
    0.999999335571001, -0.3332986075351528, 0.19946565280942133, -0.1390862760455211,
    0.09642192120998272, -0.05591225260766569, 0.02186290438464597, -0.004054551857288424,
))
_HALF_PI = np.float32(np.pi / 2)
_PI = np.float32(np.pi)
_TINY = np.finfo(np.float32).tiny
_MAX = np.finfo(np.float32).max


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Angle (N,) float32 of the points (x, y), in [-pi, pi]; ``y`` and ``x`` (N,) any real dtype."""
    y = np.asarray(y, dtype=np.float32)
    x = np.asarray(x, dtype=np.float32)
    # inf as the largest float32, so that atan2(inf, inf) is pi/4 as arctan2 has it
    ax, ay = np.minimum(np.abs(x), _MAX), np.minimum(np.abs(y), _MAX)
    # The octant's corrections below are blends, not masked ufuncs (``where=`` costs 80 µs a
    # 15,000-return frame, a multiply-add 3).
    steep = (ay > ax).astype(np.float32)  # nearer the y axis: atan(|y| / |x|) = pi/2 - atan(|x| / |y|)
    a = np.minimum(ax, ay)
    a /= np.maximum(np.maximum(ax, ay), _TINY)  # the smallest normal float32: atan2(0, 0) = 0, not NaN
    s = a * a
    p = s * _C[-1]
    p += _C[-2]
    for c in _C[-3::-1]:  # Horner in s, in place
        p *= s
        p += c
    p *= a  # atan(a), in [0, pi/4]
    p -= steep * _HALF_PI
    np.abs(p, out=p)  # pi/2 - p where steep, in [0, pi/2]
    p -= np.signbit(x).astype(np.float32) * _PI
    np.abs(p, out=p)  # pi - p in the left half-plane (x < 0, or -0.0 as arctan2 has it)
    return np.copysign(p, y, out=p)


def atan2_naive(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The reference: numpy's ``arctan2`` in float64."""
    return np.arctan2(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
