import numpy as np
import pytest

from model.pointops import (
    ball_query,
    ball_query_naive,
    farthest_point_sample,
    farthest_point_sample_naive,
    precompute_groups,
)

rng = np.random.default_rng(0)


@pytest.mark.parametrize("n_valid", [256, 100, 10])
def test_fps_fast_agrees_with_naive(n_valid):
    pts = rng.normal(size=(256, 3))
    valid = np.zeros(256, bool)
    valid[rng.choice(256, n_valid, replace=False)] = True
    np.testing.assert_array_equal(farthest_point_sample(pts, valid, 32), farthest_point_sample_naive(pts, valid, 32))


def test_fps_hand_made():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0, 2, 0]], float)
    idx = farthest_point_sample(pts, np.ones(4, bool), 3)
    assert idx.tolist() == [0, 3, 1]  # start, farthest (2 m), then the farthest from both


def test_ball_query_fast_agrees_with_naive():
    pts = rng.normal(size=(128, 3)) * 0.3
    valid = rng.random(128) > 0.2
    centroids = pts[farthest_point_sample(pts, valid, 16)]
    fast = ball_query(pts, valid, centroids, 0.2, 8)
    naive = ball_query_naive(pts, valid, centroids, 0.2, 8)
    d_fast = np.linalg.norm(pts[fast] - centroids[:, None], axis=-1)
    d_naive = np.linalg.norm(pts[naive] - centroids[:, None], axis=-1)
    np.testing.assert_allclose(np.sort(d_fast, 1), np.sort(d_naive, 1))  # same neighbours up to ties
    assert valid[fast].all()


def test_ball_query_pads_with_nearest():
    pts = np.array([[0, 0, 0], [0.05, 0, 0], [5, 0, 0]], float)
    out = ball_query(pts, np.ones(3, bool), pts[:1], 0.1, 4)
    assert out.tolist() == [[0, 1, 0, 0]]


def test_groups_shapes_and_empty_frame():
    pts = rng.normal(size=(256, 3)) * 0.3
    g = precompute_groups(pts, np.ones(256, bool), sa1=(64, 0.15, 16), sa2=(16, 0.35, 8))
    assert g["c1"].shape == (64,) and g["g1"].shape == (64, 16) and g["c2"].shape == (16,) and g["g2"].shape == (16, 8)
    assert g["g2"].max() < 64
    empty = precompute_groups(np.zeros((256, 3)), np.zeros(256, bool), sa1=(64, 0.15, 16), sa2=(16, 0.35, 8))
    assert all(np.isfinite(v).all() for v in empty.values())


def test_groups_agree_with_the_per_layer_ops():
    pts = rng.normal(size=(256, 3)) * 0.3
    valid = rng.random(256) > 0.3
    g = precompute_groups(pts, valid, sa1=(64, 0.15, 16), sa2=(16, 0.35, 8))
    c1 = farthest_point_sample(pts, valid, 64)
    np.testing.assert_array_equal(g["c1"], c1)
    d_fast = np.linalg.norm(pts[g["g1"]] - pts[c1][:, None], axis=-1)
    d_ref = np.linalg.norm(pts[ball_query(pts, valid, pts[c1], 0.15, 16)] - pts[c1][:, None], axis=-1)
    np.testing.assert_allclose(d_fast, d_ref, atol=1e-9)
    p1 = pts[c1]
    np.testing.assert_array_equal(g["c2"], farthest_point_sample(p1, np.ones(64, bool), 16))


@pytest.mark.parametrize("radius, k", [(0.15, 16), (0.35, 8), (0.05, 4), (10.0, 16), (0.3, 300)])
def test_ball_d2_agrees_with_the_per_row_selection(radius, k):
    from model.pointops import _ball_d2, _ball_d2_partition, _fps_d2, _pairwise_d2

    pts = rng.normal(size=(200, 3)) * 0.3
    d2 = _pairwise_d2(pts)
    rows = d2[_fps_d2(d2, 64)]
    np.testing.assert_array_equal(_ball_d2(rows, radius, k), _ball_d2_partition(rows, radius, k))


def test_ball_d2_ties_resolve_as_the_per_row_selection():
    from model.pointops import _ball_d2, _ball_d2_partition, _pairwise_d2

    pts = np.round(rng.normal(size=(120, 3)) * 0.3, 1)  # a coarse grid: duplicates and equal distances
    d2 = _pairwise_d2(pts)
    np.testing.assert_array_equal(_ball_d2(d2[:40], 0.3, 8), _ball_d2_partition(d2[:40], 0.3, 8))
    far = np.full((2, 5), np.inf)
    far[:, 0] = [1.0, 2.0]  # nothing inside: padded with the nearest
    assert _ball_d2(far, 0.5, 3).tolist() == [[0, 0, 0], [0, 0, 0]]


def test_pairwise_d2_is_the_expanded_formula_bit_for_bit():
    from model.pointops import _pairwise_d2

    pts = rng.normal(size=(50, 3))
    sq = np.sum(pts * pts, axis=1)
    want = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (pts @ pts.T), 0.0)
    np.fill_diagonal(want, 0.0)
    np.testing.assert_array_equal(_pairwise_d2(pts), want)
