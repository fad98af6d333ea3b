"""model.pose: where the root translation goes, tested once for every output that uses it."""

from __future__ import annotations

import numpy as np
import pytest

from model.kinematics import forward_kinematics
from model.pose import PoseFrame, local_translations, stack_poses, wire_root
from model.rotations import quat_from_axis_angle, quat_mul
from model.skeleton import bandai_skeleton, bandai_tpose_rotations

SK = bandai_skeleton()


def _pose(rng, root=(0.4, 0.93, 2.5)) -> PoseFrame:
    rot = quat_mul(quat_from_axis_angle(rng.normal(scale=0.4, size=(22, 3))), bandai_tpose_rotations())
    rot[0] = [0, 0, 0, 1]  # joint_Root is the identity: the pelvis' local rotation is global
    offsets = SK.offsets * (1 + 0.05 * rng.standard_normal((22, 1)))
    pose = PoseFrame(np.asarray(root, float), rot, offsets, np.array([1.0, 0.0]), np.zeros((22, 3)))
    return pose.copy(positions=forward_kinematics(SK.parents, pose.l_translations("origin"), rot)[0])


def test_both_root_forms_give_the_same_joints_and_differ_only_at_joint_0():
    pose = _pose(np.random.default_rng(0))
    origin, floor = pose.l_translations("origin"), pose.l_translations("floor")
    g_origin = forward_kinematics(SK.parents, origin, pose.rotations)[0]
    g_floor = forward_kinematics(SK.parents, floor, pose.rotations)[0]
    np.testing.assert_allclose(g_origin[1:], g_floor[1:], atol=1e-12)
    np.testing.assert_allclose(g_origin[1], pose.root_position, atol=1e-12)  # Hips is the root position
    np.testing.assert_allclose(g_origin[0], 0.0)  # origin form: joint_Root at the world origin
    np.testing.assert_allclose(g_floor[0], pose.wire_root, atol=1e-12)  # floor form: the wire root
    np.testing.assert_allclose(origin[2:], pose.offsets[2:])
    np.testing.assert_allclose(floor[1:], pose.offsets[1:])


def test_the_wire_root_is_on_the_floor_under_the_pelvis():
    pose = _pose(np.random.default_rng(1), root=(1.0, 0.95, -2.0))
    assert abs(pose.wire_root[1] - (0.95 - pose.offsets[1, 1])) < 1e-12
    np.testing.assert_allclose(pose.wire_root[[0, 2]], [1.0, -2.0], atol=1e-9)  # Hips' rest offset is vertical


def test_batched_forms_match_the_frame_by_frame_ones():
    rng = np.random.default_rng(2)
    poses = [_pose(rng, root=(0.1 * k, 0.9, 2.0)) for k in range(5)]
    a = stack_poses(poses)
    for form in ("origin", "floor"):
        batched = local_translations(a["root_position"], a["rotations"], a["offsets"], root=form)  # (5, J, 3)
        for k, p in enumerate(poses):
            np.testing.assert_allclose(batched[k], p.l_translations(form), atol=1e-12)
    np.testing.assert_allclose(wire_root(a["root_position"], a["rotations"], a["offsets"]),
                               np.stack([p.wire_root for p in poses]), atol=1e-12)
    # one skeleton's offsets (J, 3) broadcast over the frames
    shared = local_translations(a["root_position"], a["rotations"], SK.offsets, root="origin")
    assert shared.shape == (5, 22, 3) and np.allclose(shared[:, 1], a["root_position"])


def test_a_bad_form_and_an_empty_list_are_refused():
    pose = _pose(np.random.default_rng(3))
    with pytest.raises(ValueError, match="root must be one of"):
        pose.l_translations("ceiling")
    with pytest.raises(ValueError, match="no poses"):
        stack_poses([])
