"""Point-cloud ops for PointNet++, in numpy: farthest point sampling and ball query.

They depend on the points only, never on weights, so the dataset builder runs them once per
frame and training reads the indices from the cache; the live path runs them once per arriving
frame. Each op has a slow `_naive` twin that is obviously correct; tests check they agree.

Shapes: N points, S sampled centroids, K neighbours.
"""

from __future__ import annotations

import numpy as np


def farthest_point_sample(points: np.ndarray, valid: np.ndarray, n_samples: int) -> np.ndarray:
    """Indices (S,) of `n_samples` valid points, each the farthest from those already chosen.

    points (N, 3), valid (N,) bool. Starts at the first valid point. With fewer valid points
    than S, indices repeat (the set is exhausted and later picks return to chosen points).
    """
    valid_idx = np.flatnonzero(valid)
    out = np.zeros(n_samples, dtype=np.int64)
    if len(valid_idx) == 0:
        return out
    pts = points[valid_idx]
    # All pairwise distances up front: the loop is then two small vector ops a pick.
    sq = np.sum(pts * pts, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (pts @ pts.T), 0.0)  # (V, V)
    np.fill_diagonal(d2, 0.0)
    dist = np.full(len(pts), np.inf)
    current = 0
    for s in range(n_samples):
        out[s] = valid_idx[current]
        np.minimum(dist, d2[current], out=dist)
        current = int(dist.argmax())
    return out


def farthest_point_sample_naive(points: np.ndarray, valid: np.ndarray, n_samples: int) -> np.ndarray:
    chosen: list[int] = []
    candidates = [i for i in range(len(points)) if valid[i]]
    if not candidates:
        return np.zeros(n_samples, dtype=np.int64)
    chosen.append(candidates[0])
    while len(chosen) < n_samples:
        best, best_d = candidates[0], -1.0
        for i in candidates:
            d = min(float(np.sum((points[i] - points[c]) ** 2)) for c in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return np.asarray(chosen, dtype=np.int64)


def ball_query(
    points: np.ndarray, valid: np.ndarray, centroids: np.ndarray, radius: float, k: int
) -> np.ndarray:
    """Indices (S, K) of up to K valid points within `radius` of each centroid (S, 3).

    Neighbours are the K nearest inside the ball; slots past the count repeat the nearest one
    (the centroid's own point when it is one of `points`), as PointNet++ pads groups.
    """
    d2 = np.sum((centroids[:, None, :] - points[None, :, :]) ** 2, axis=-1)  # (S, N)
    d2 = np.where(valid[None, :], d2, np.inf)
    return _ball_d2(d2, radius, k)


def ball_query_naive(
    points: np.ndarray, valid: np.ndarray, centroids: np.ndarray, radius: float, k: int
) -> np.ndarray:
    out = np.zeros((len(centroids), k), dtype=np.int64)
    for s, c in enumerate(centroids):
        d = [(float(np.sum((p - c) ** 2)), i) for i, p in enumerate(points) if valid[i]]
        d.sort()
        nearest = d[0][1] if d else 0
        inside = [i for dd, i in d if dd <= radius * radius][:k]
        out[s] = inside + [nearest] * (k - len(inside)) if inside else [nearest] * k
    return out


def _pairwise_d2(points: np.ndarray) -> np.ndarray:
    """(V, V) squared distances, |p|^2 + |q|^2 - 2 p.q clamped at 0, zero diagonal.

    In place where there were three temporaries: the same operations in the same order, so the
    same bits (the samplings downstream compare distances exactly). Doubling a factor instead of
    the product is exact too, and touches V x 3 numbers, not V x V.
    """
    sq = np.sum(points * points, axis=1)
    gram = (2.0 * points) @ points.T
    d2 = sq[:, None] + sq[None, :]
    d2 -= gram
    np.maximum(d2, 0.0, out=d2)
    np.fill_diagonal(d2, 0.0)
    return d2


def _fps_d2(d2: np.ndarray, n_samples: int) -> np.ndarray:
    out = [0] * n_samples
    dist = np.full(len(d2), np.inf)
    current = 0
    minimum, argmax = np.minimum, dist.argmax
    for s in range(n_samples):
        out[s] = current
        minimum(dist, d2[current], out=dist)
        current = int(argmax())
    return np.array(out, dtype=np.int64)


def _ball_d2(rows: np.ndarray, radius: float, k: int) -> np.ndarray:
    """rows (S, V) squared distances (inf: not a candidate) -> (S, K) column indices, as `ball_query`.

    Only the pairs inside the balls are sorted (about K a row, not V), all rows in one argsort of
    the key 2 row + d / r^2 (rows apart, and in a row the key never reorders two
    distances, it can only make them equal). A tie in that key, or a row with nothing inside,
    goes to `_ball_d2_partition`, the per-row selection this replaced, so that ties resolve as
    they always did (a float16 cache has them; live float32 clouds practically never).
    """
    S, V = rows.shape
    r2 = radius * radius
    flat = rows.ravel()
    inside = np.flatnonzero(flat <= r2)  # row-major: row by row
    row = inside // V
    key = 2.0 * row + flat[inside] * (1.0 / r2) if r2 > 0 else 2.0 * row
    order = np.argsort(key)
    key = key[order]
    counts = np.bincount(row, minlength=S)
    if len(inside) == 0 or not counts.all() or (key[1:] == key[:-1]).any():
        return _ball_d2_partition(rows, radius, k)
    inside, row = inside[order], row[order]
    col = inside - row * V
    starts = np.cumsum(counts) - counts  # (S,) each row's first, its nearest
    rank = np.arange(len(inside)) - starts[row]
    keep = rank < k
    out = np.repeat(col[starts][:, None], k, axis=1)  # (S, K) padded with the nearest
    out[row[keep], rank[keep]] = col[keep]
    return out


def _ball_d2_partition(rows: np.ndarray, radius: float, k: int) -> np.ndarray:
    """`_ball_d2` by a K-selection over every column of each row (ties: as argpartition leaves them)."""
    kk = min(k, rows.shape[1])
    near = np.argpartition(rows, kk - 1, axis=1)[:, :kk]
    near_d = np.take_along_axis(rows, near, axis=1)
    order = np.argsort(near_d, axis=1, kind="stable")
    near = np.take_along_axis(near, order, axis=1)
    near_d = np.take_along_axis(near_d, order, axis=1)
    out = np.where(near_d <= radius * radius, near, near[:, :1])
    if kk < k:
        out = np.concatenate([out, np.repeat(out[:, :1], k - kk, axis=1)], axis=1)
    return out.astype(np.int64)


def precompute_groups(
    points: np.ndarray, valid: np.ndarray, *, sa1: tuple[int, float, int], sa2: tuple[int, float, int]
) -> dict[str, np.ndarray]:
    """The two local set-abstraction groupings of one frame (the third layer is global).

    points (N, 3) centred, valid (N,). sa = (centroids S, radius, neighbours K).
    Returns c1 (S1,), g1 (S1, K1) into the points; c2 (S2,), g2 (S2, K2) into the S1 centroids.
    Same result as `farthest_point_sample` + `ball_query` per layer, from one distance matrix:
    the distances among the first layer's centroids are a block of it.
    """
    s1, r1, k1 = sa1
    s2, r2, k2 = sa2
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return {"c1": np.zeros(s1, np.int64), "g1": np.zeros((s1, k1), np.int64),
                "c2": np.zeros(s2, np.int64), "g2": np.zeros((s2, k2), np.int64)}
    d2 = _pairwise_d2(points[idx].astype(np.float64))  # (V, V)
    c1_local = _fps_d2(d2, s1)  # (S1,) into the valid points
    rows = d2[c1_local]  # (S1, V)
    g1 = idx[_ball_d2(rows, r1, k1)]  # (S1, K1) into all points
    d2c = rows[:, c1_local]  # (S1, S1)
    c2 = _fps_d2(d2c, s2)
    g2 = _ball_d2(d2c[c2], r2, k2)
    return {"c1": idx[c1_local], "g1": g1, "c2": c2, "g2": g2}
