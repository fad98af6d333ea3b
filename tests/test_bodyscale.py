"""Body scale from the observed cloud (model.bodyscale)."""

import numpy as np
import pytest

from model.bodyscale import HEAD_TOP, BodyScale, scale_pose
from model.kinematics import forward_kinematics
from model.pose import PoseFrame
from model.skeleton import bandai_skeleton, standing_rotations

SK = bandai_skeleton()


def _standing_pose(scale: float = 1.0, x: float = 0.5, z: float = 3.0) -> PoseFrame:
    rot = standing_rotations().copy()
    rot[0] = [0.0, 0.0, 0.0, 1.0]
    offsets = SK.offsets * scale
    g0, _ = forward_kinematics(SK.parents, offsets, rot)
    root = np.array([x, -g0[:, 1].min() + g0[1, 1], z])  # feet on the floor
    l_trans = offsets.copy()
    l_trans[0] = 0.0
    l_trans[1] = root
    pos, _ = forward_kinematics(SK.parents, l_trans, rot)
    return PoseFrame(root, rot, offsets, np.array([1.0, 1.0]), pos)


def _cloud(pose: PoseFrame, n: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points on the bones, and a few at the top of the head (its joint + HEAD_TOP)."""
    rng = np.random.default_rng(seed)
    j = rng.integers(2, SK.n_joints, n)
    a = rng.random((n, 1))
    pts = pose.positions[j] * a + pose.positions[SK.parents[j]] * (1 - a)
    pts[:8] = pose.positions[SK.index("Head")] + np.array([0.0, HEAD_TOP, 0.0])
    return pts, np.ones(n, bool)


def test_scale_pose_keeps_the_feet_on_the_floor_and_scales_the_bones():
    pose = _standing_pose()
    big = scale_pose(pose, 1.2)
    bones = np.arange(2, SK.n_joints)
    np.testing.assert_allclose(np.linalg.norm(big.offsets[bones], axis=1),
                               1.2 * np.linalg.norm(pose.offsets[bones], axis=1))
    assert big.root_position[1] == pytest.approx(1.2 * pose.root_position[1])
    assert big.positions[:, 1].min() == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(big.root_position[[0, 2]], pose.root_position[[0, 2]])
    # the positions are the forward kinematics of the scaled pose
    l_trans = big.offsets.copy()
    l_trans[0] = 0.0
    l_trans[1] = big.root_position
    np.testing.assert_allclose(forward_kinematics(SK.parents, l_trans, big.rotations)[0][1:], big.positions[1:],
                               atol=1e-9)
    np.testing.assert_array_equal(big.rotations, pose.rotations)


def test_a_taller_person_is_seen_as_taller():
    predicted = _standing_pose(1.0)  # the network's skeleton: the actors' size
    bs = BodyScale(SK, top_ratio=1.0)
    for k in range(10):
        pts, valid = _cloud(_standing_pose(1.2), seed=k)  # the person is 20 % taller
        out = bs.apply(predicted, pts, valid)
    assert bs.scale == pytest.approx(1.2, abs=0.03)
    assert out.offsets[5] == pytest.approx(bs.scale * predicted.offsets[5])
    # the same person as the network predicts: scale 1, the pose untouched
    bs.reset()
    pts, valid = _cloud(predicted)
    assert bs.apply(predicted, pts, valid).root_position[1] == pytest.approx(predicted.root_position[1], rel=0.01)


def test_too_few_points_or_a_reset_keep_the_network_size():
    predicted = _standing_pose()
    bs = BodyScale(SK, min_points=50)
    pts, valid = _cloud(_standing_pose(1.3), n=40)
    assert bs.apply(predicted, pts, valid) is predicted and bs.scale == 1.0
    pts, valid = _cloud(_standing_pose(2.0))
    bs.apply(predicted, pts, valid)
    assert bs.scale == 1.35  # clamped to the limits
    bs.reset()
    assert bs.scale == 1.0
    with pytest.raises(ValueError, match="limits"):
        BodyScale(SK, limits=(1.1, 1.3))


def test_percentile_98_is_numpys():
    from model.bodyscale import percentile_98

    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 50, 51, 137, 256, 1000):
        a = rng.random(n) * 2.0 - 0.3
        assert abs(percentile_98(a) - np.percentile(a, 98)) < 1e-9, n
        b = a.astype(np.float32)  # numpy interpolates in float32 there: its rounding, not ours
        assert abs(percentile_98(b) - np.percentile(b.astype(np.float64), 98)) < 1e-9, n
    a[5] = np.nan
    assert np.isnan(percentile_98(a)) and np.isnan(np.percentile(a, 98))
    with pytest.raises(ValueError, match="non-empty 1-D"):
        percentile_98(np.zeros(0))


def test_running_median_is_numpys_over_the_window():
    from collections import deque

    from model.bodyscale import RunningMedian

    rng = np.random.default_rng(2)
    fast, window = RunningMedian(40), deque(maxlen=40)
    for _ in range(300):
        v = float(np.round(rng.normal(), 1))  # repeats: removal must take one equal value
        fast.append(v)
        window.append(v)
        assert fast.median() == float(np.median(window)) and len(fast) == len(window)
    fast.clear()
    assert len(fast) == 0
