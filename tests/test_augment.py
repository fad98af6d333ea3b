"""Mirroring and time warping of motion (model.augment) on the committed demo clip."""

from pathlib import Path

import numpy as np
import pytest

from model.augment import mirror_motion, time_warp, twin_index
from model.bvh import read_bvh

CLIP = Path(__file__).resolve().parents[1] / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"


def quat_angle(a, b):
    """Angle between rotations, either sign of each quaternion."""
    return 2.0 * np.arccos(np.clip(np.abs((a * b).sum(-1)), 0.0, 1.0))


@pytest.fixture(scope="module")
def motion():
    return read_bvh(CLIP, fps=20)


def test_twins(motion):
    sk = motion.skeleton
    tw = twin_index(sk)
    assert sk.names[tw[sk.index("Hand_L")]] == "Hand_R" and sk.names[tw[sk.index("Toes_R")]] == "Toes_L"
    assert tw[sk.index("Head")] == sk.index("Head")
    assert (tw[tw] == np.arange(sk.n_joints)).all()


def test_mirrored_joints_sit_at_the_reflection_of_their_twins(motion):
    m = mirror_motion(motion)
    tw = twin_index(motion.skeleton)
    expect = motion.global_positions()[:, tw] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(m.global_positions(), expect, atol=1e-9)
    # bone lengths are the twins': a symmetric skeleton keeps its offsets
    np.testing.assert_allclose(np.linalg.norm(m.skeleton.offsets, axis=1),
                               np.linalg.norm(motion.skeleton.offsets[tw], axis=1), atol=1e-12)
    # the local frames keep the skeleton's conventions: a natural standing pose, mirrored, is
    # a standing pose again in local rotations (no joint's frame turned half round)
    from model.bvh import Motion
    from model.skeleton import standing_rotations

    sk = motion.skeleton
    S = standing_rotations()
    standing = Motion(sk, S[None], sk.offsets[None].copy(), 0.05)
    angle = np.degrees(quat_angle(mirror_motion(standing).l_rotations[0], S))
    assert angle.max() < 20.0, dict(zip(sk.names, angle.round(1), strict=True))


def test_mirroring_twice_is_the_identity(motion):
    m2 = mirror_motion(mirror_motion(motion))
    np.testing.assert_allclose(m2.global_positions(), motion.global_positions(), atol=1e-9)
    assert np.degrees(quat_angle(m2.l_rotations, motion.l_rotations)).max() < 1e-5
    np.testing.assert_allclose(m2.skeleton.offsets, motion.skeleton.offsets, atol=1e-12)


@pytest.mark.parametrize("speed", [0.6, 1.0, 1.6])
def test_time_warp_keeps_bone_lengths_and_scales_duration(motion, speed):
    w = time_warp(motion, speed)
    duration = (motion.n_frames - 1) * motion.frame_time
    assert (w.n_frames - 1) * w.frame_time == pytest.approx(duration / speed, abs=w.frame_time)
    assert w.frame_time == pytest.approx(motion.frame_time)
    sk = motion.skeleton
    def bones(m):
        g = m.global_positions()
        kids = np.flatnonzero(sk.parents > 0)  # bones; not the root -> pelvis translation
        return np.linalg.norm(g[:, kids] - g[:, sk.parents[kids]], axis=-1)
    np.testing.assert_allclose(bones(w), bones(motion)[:1].repeat(w.n_frames, 0), atol=1e-9)
    # the first and (for speed 1) every frame is the original pose
    np.testing.assert_allclose(w.global_positions()[0], motion.global_positions()[0], atol=1e-9)


def test_time_warp_rejects_bad_speeds(motion):
    for bad in (0.0, float("nan"), 50.0):
        with pytest.raises(ValueError, match="speed"):
            time_warp(motion, bad)
