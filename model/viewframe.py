"""The view frame: each frame turned about the vertical so the sensor's ray to the person is +z.

The calibrated world has its origin under the sensor (y up). A frame whose cloud has its
horizontal centroid at (cx, cz) is seen along the direction yaw = atan2(cx, cz); turning it by
-yaw about +y puts the person straight ahead of the sensor, so the network meets one direction
to the sensor instead of the whole field of view, and the pelvis lies behind the visible surface
along +z whatever the person's place in the room. Turning about the vertical keeps every
distance, so the point groupings (farthest point sampling, ball query) computed in the world stay
valid in the view frame.

What turns with the frame: the cloud, the centroid offsets of the history frames, and the
vectors of the global features g (`model.features`: the pelvis position relative to the
centroid, the pelvis rotation's two 6D columns, the pelvis velocity and angular velocity). The
local features x are in the pelvis' own frame and do not change. Contacts do not change.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# The 3-vectors of g (start index of each): position, the rotation's first and second columns
# (6D: columns of the rotation matrix, `model.rotations.sixd_from_matrix`), velocity, angular velocity.
G_VECTORS = (0, 3, 6, 9, 12)


def view_yaw(centroids: np.ndarray) -> np.ndarray:
    """Centroids (..., 3) in the calibrated world -> the yaw (...,) of the sensor's ray to each, rad."""
    c = np.asarray(centroids, dtype=np.float64)
    return np.arctan2(c[..., 0], c[..., 2])


def turn(vectors: np.ndarray, yaw: np.ndarray | float) -> np.ndarray:
    """Vectors (..., 3) turned by ``yaw`` about +y (broadcast over the leading dimensions):
    (x, z) -> (x cos + z sin, -x sin + z cos), the rotation R_y(yaw). One yaw (a Python float,
    the live step's case) is one 2 x 2 product on (x, z)."""
    v = np.asarray(vectors)
    if isinstance(yaw, float):
        c, s = math.cos(yaw), math.sin(yaw)
        out = v.copy()
        out[..., 0::2] = v[..., 0::2] @ np.array([[c, -s], [s, c]], dtype=v.dtype)
        return out
    c, s = np.cos(yaw), np.sin(yaw)
    c, s = np.asarray(c)[..., None], np.asarray(s)[..., None]
    x, y, z = v[..., 0:1], v[..., 1:2], v[..., 2:3]
    return np.concatenate([x * c + z * s, y, -x * s + z * c], axis=-1).astype(v.dtype, copy=False)


def turn_g(g: np.ndarray, yaw: np.ndarray | float) -> np.ndarray:
    """Global features (..., 17) with their five 3-vectors turned by ``yaw`` about +y. One frame's
    g (17,) and one yaw (a Python float) go on Python floats: numpy's per-call cost is the whole
    cost at that size."""
    if isinstance(yaw, float) and np.ndim(g) == 1:
        c, s = math.cos(yaw), math.sin(yaw)
        vals = np.asarray(g).tolist()
        for i in G_VECTORS:
            x, z = vals[i], vals[i + 2]
            vals[i], vals[i + 2] = x * c + z * s, -x * s + z * c
        return np.array(vals, dtype=np.asarray(g).dtype)
    g = np.array(g, copy=True)
    yaw = np.asarray(yaw)
    for i in G_VECTORS:
        g[..., i : i + 3] = turn(g[..., i : i + 3], yaw)
    return g


def turn_torch(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """`turn` for tensors: vectors (..., 3), yaw broadcastable to (...)."""
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    x, y, z = vectors[..., 0:1], vectors[..., 1:2], vectors[..., 2:3]
    return torch.cat([x * c + z * s, y, -x * s + z * c], dim=-1)


def turn_g_torch(g: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """`turn_g` for tensors: raw (not normalised) g (..., 17), yaw broadcastable to (...)."""
    parts = [turn_torch(g[..., i : i + 3], yaw) for i in G_VECTORS]
    return torch.cat(parts + [g[..., 15:]], dim=-1)
