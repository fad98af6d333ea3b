"""Bounded work on a dense frame (calibration.thinning and the Segmenter's use of it)."""

import numpy as np
import pytest

from calibration import synthetic as sy
from calibration.ground import estimate_ground
from calibration.segment import SegmentConfig, Segmenter
from calibration.spherical import SphericalBackground
from calibration.store import Calibration
from calibration.thinning import in_wedge, in_wedge_naive, stride, wedge_normals
from model.sensor import SensorSpec

# A 360-degree, 128-ring sensor with 1024 columns: 131,072 rays a frame, sent ring by ring.
DENSE = SensorSpec(h_fov_deg=360.0, v_fov_deg=45.0, rows=128, cols=1024, max_range=20.0)
ROOM = sy.Room(furniture=(sy.Box((1.2, 0.0, 2.4), (2.4, 0.74, 3.4)),))
T = sy.sensor_transform(1.3, np.deg2rad(-5.0), np.deg2rad(1.0))


def test_stride_hand_cases():
    assert stride(100, 0) == 1 and stride(100, 100) == 1 and stride(0, 10) == 1
    assert stride(101, 100) == 2 and stride(132_500, 8000) == 17 and stride(10_752, 10_752) == 1
    for n in (1, 7999, 8000, 8001, 65_536, 132_500):
        k = stride(n, 8000)
        assert -(-n // k) <= 8000 and (k == 1 or -(-n // (k - 1)) > 8000)  # the smallest that fits


def test_wedge_against_the_naive_one():
    rng = np.random.default_rng(0)
    R = sy.sensor_rotation(np.deg2rad(-20.0), np.deg2rad(4.0), np.deg2rad(30.0))
    origin = np.array([0.5, 1.4, -0.2])
    g_person = origin + rng.normal([2.5, -0.6, 1.5], [0.2, 0.5, 0.2], size=(200, 3))
    g_normals = wedge_normals(g_person, origin, 0.2)
    s_points = rng.uniform(-6, 6, size=(5000, 3)).astype(np.float32)
    s_points[:3] = np.nan
    fast = in_wedge(s_points, g_normals @ R)  # world normals to the sensor frame: n . (R s) = (R^T n) . s
    naive = in_wedge_naive(s_points, R, g_person, origin, 0.2)
    assert fast.sum() > 100 and not fast[:3].any()
    np.testing.assert_array_equal(fast, naive)


def test_wedge_hand_made():
    # the sensor at the origin, a person 3 m along +x: inside within 0.2 m (about 3.8 deg) of it
    g_person = np.array([[3.0, y, z] for y in (0.1, 1.0, 1.7) for z in (-0.2, 0.2)])
    n = wedge_normals(g_person, np.zeros(3), 0.2)
    assert n.shape == (4, 3) and np.allclose(n[:2, 1], 0.0)  # two vertical sides, a floor and a ceiling
    world = lambda deg, r=3.0, y=1.0: [r * np.cos(np.radians(deg)), y, r * np.sin(np.radians(deg))]  # noqa: E731
    probe = np.array([world(0), world(7.0), world(-7.0), world(9.0), world(180.0), world(0, 6.0, 2.5)])
    assert in_wedge(probe, n).tolist() == [True, True, True, False, False, True]
    # tilts along +x: the person spans atan2(0.1, 3) - 3.8 deg = -1.9 deg to atan2(1.7, 3) + 3.3 deg = 32.8 deg
    probe = np.array([world(0, 3.0, 0.0), world(0, 3.0, -0.5), world(0, 3.0, 2.5), world(0, 9.0, 5.0)])
    assert in_wedge(probe, n).tolist() == [True, False, False, True]
    # points nearly across their mean direction (one within the pad of the sensor's plane across
    # it) have no tilt about that direction: the vertical sides only
    assert wedge_normals(np.array([[0.4, 1.0, 1.0], [3.4, 0.6, -2.8]]), np.zeros(3), 0.2).shape == (2, 3)
    # points all round the sensor have no wedge
    ring = np.array([world(a) for a in range(0, 360, 30)])
    assert wedge_normals(ring, np.zeros(3), 0.2) is None


class _CountingBackground:
    """The background, counting how many returns each frame puts through its test."""

    def __init__(self, background):
        self.inner, self.sizes = background, []

    def foreground_mask(self, s_points):
        self.sizes.append(len(s_points))
        return self.inner.foreground_mask(s_points)


class _Counted:
    def __init__(self, calibration):
        self._calibration = calibration
        self.background = _CountingBackground(calibration.background)

    def __getattr__(self, name):
        return getattr(self._calibration, name)


@pytest.fixture(scope="module")
def dense():
    rng = np.random.default_rng(0)
    empty = [sy.render(DENSE, T, ROOM, rng=rng)[0] for _ in range(3)]
    background = SphericalBackground(az_bin_deg=360.0 / 1024, el_bin_deg=45.0 / 128).fit(empty)
    calibration = Calibration(sensor=DENSE).with_ground(estimate_ground(empty)).with_background(background)
    walk = [sy.render(DENSE, T, ROOM, [sy.person(0.3 + 0.1 * i, 2.2 + 0.5 * i, phase=0.5 * i)], rng=rng)
            for i in range(6)]
    return calibration, walk


def test_a_dense_frame_is_thinned_before_the_background_test(dense):
    calibration, walk = dense
    config = SegmentConfig()
    counted = _Counted(calibration)
    segmenter = Segmenter(counted, config)
    tp = fp = fn = 0
    for i, (points, truth) in enumerate(walk):
        assert len(points) > 120_000
        counted.background.sizes.clear()
        result = segmenter.apply(points)
        # the first frame looks for the person (its stride candidates seed up to roi_returns more);
        # the others follow it, the stride thinned to follow_returns
        budget = config.max_returns + 2 * config.roi_returns if i == 0 else config.follow_returns + config.roi_returns
        assert sum(counted.background.sizes) <= budget, (i, counted.background.sizes)
        assert result.found and result.examined is not None
        examined = result.examined_mask()
        assert len(np.unique(result.examined)) == len(result.examined) == len(result.world_points)
        assert len(result.examined) <= budget
        assert not (result.foreground & ~examined).any()  # only examined returns are labelled
        # world_points row i is return examined[i]
        R, t = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(result.world_points, points[result.examined] @ R.T + t, atol=1e-4)
        np.testing.assert_allclose(result.person_world(), points[result.foreground] @ R.T + t, atol=1e-4)
        assert result.foreground.sum() >= config.n_points and result.valid.all()  # enough for the 256 sample
        truth = truth & examined
        tp += (result.foreground & truth).sum()
        fp += (result.foreground & ~truth).sum()
        fn += (~result.foreground & truth).sum()
    assert tp / (tp + fp) >= 0.98 and tp / (tp + fn) >= 0.95, (tp, fp, fn)


def test_a_followed_person_gets_a_sample_sized_to_the_network(dense):
    """While following, the wedge's sample aims at person_returns of the person's returns: the
    person of this walk fills much of its wedge, so the wedge takes fewer returns than with
    person_returns off, and the person keeps at least the network's 256."""
    calibration, walk = dense
    config = SegmentConfig()
    sized, unsized = Segmenter(calibration, config), Segmenter(calibration, SegmentConfig(person_returns=0))
    for i, (points, _) in enumerate(walk):
        a, b = sized.apply(points), unsized.apply(points)
        assert a.found and b.found
        if i < 2:
            continue  # the first frame looks for the person; the second sizes the wedge from it
        n_stride = -(-len(points) // stride(len(points), config.follow_returns))
        wedge_a, wedge_b = len(a.examined) - n_stride, len(b.examined) - n_stride
        assert wedge_a < wedge_b <= config.roi_returns, (i, wedge_a, wedge_b)
        assert config.n_points <= a.foreground.sum() <= 2 * config.person_returns, (i, a.foreground.sum())


def test_a_person_who_leaves_the_wedge_is_searched_for_on_the_same_frame(dense):
    """A followed person who jumps (a replay that loops, someone new) is outside last frame's
    wedge, and a stride this thin (1,000 of 131,072 returns, every 132nd: every 46 degrees of a
    ring) cannot find them: the frame is searched again as if no one were followed."""
    calibration, walk = dense
    segmenter = Segmenter(calibration, SegmentConfig(follow_returns=1000))
    for points, _ in walk[:3]:
        assert segmenter.apply(points).found
    points, truth = sy.render(DENSE, T, ROOM, [sy.person(-2.0, 3.0, phase=1.0)], rng=np.random.default_rng(5))
    result = segmenter.apply(points)
    assert result.found, result.reason
    assert truth[result.foreground].mean() >= 0.98 and result.foreground.sum() >= 256
    assert segmenter.apply(points).found  # and followed from there


def test_thinned_finds_what_every_return_finds(dense):
    calibration, walk = dense
    full = Segmenter(calibration, SegmentConfig(max_returns=0))
    thin = Segmenter(calibration)
    for points, _ in walk:
        a, b = full.apply(points), thin.apply(points)
        assert a.examined is None and b.examined is not None
        assert a.found and b.found
        # where both look, the same labels (but for a few at the edges: clustering and outlier
        # removal see a different set of neighbours)
        both = a.foreground & b.examined_mask()
        assert (b.foreground ^ both).sum() <= 0.02 * both.sum(), ((b.foreground ^ both).sum(), both.sum())
        assert np.linalg.norm(a.centroid - b.centroid) < 0.05


def test_an_unordered_dense_frame_still_gets_the_person(dense):
    # returns shuffled (no ray order): the coarse stride still finds the person, and what it
    # labels is the person's, only fewer of them
    calibration, walk = dense
    points, truth = walk[2]
    order = np.random.default_rng(1).permutation(len(points))
    segmenter = Segmenter(calibration)
    for _ in range(2):  # the second frame has a wedge from the first
        result = segmenter.apply(points[order])
        assert result.found
        assert (truth[order][result.foreground]).mean() >= 0.98


def test_a_frame_within_the_budget_is_not_thinned(dense):
    calibration, walk = dense
    points, _ = walk[0]
    result = Segmenter(calibration, SegmentConfig(max_returns=len(points))).apply(points)
    assert result.examined is None and np.isfinite(result.world_points).all()


@pytest.mark.slow  # two short simulated sessions, about 8 s
def test_d455_regrow_recovers_the_legs(monkeypatch):
    """A short simulated D455 session (its 2 % depth noise at 4 m): with the regrow its recall
    at 2-5 m meets the target, without it it does not (the lower legs against the floor)."""
    pytest.importorskip("sim.session")
    import calibration.policy as policy
    from calibration.evaluate import TARGETS, evaluate_session
    from formats.profiles import PROFILES

    assert policy.segment_parameters(PROFILES["d455"])["regrow_radius"] > 0
    assert all("regrow_radius" not in policy.segment_parameters(p) for n, p in PROFILES.items() if n != "d455")
    kwargs = dict(profile="d455", max_frames=20, empty=5)
    row = evaluate_session(1, **kwargs)
    assert row["frames_2_5m"] >= 20
    assert row["precision"] >= TARGETS["precision"] and row["recall"] >= TARGETS["recall"], row
    monkeypatch.setattr(policy, "NOISY_AT_4M", 1.0)  # no profile is noisy: no regrow
    plain = evaluate_session(1, **kwargs)
    assert plain["frames_2_5m"] == row["frames_2_5m"]
    assert plain["recall"] < TARGETS["recall"] and row["recall"] >= plain["recall"] + 0.03, (row, plain)
