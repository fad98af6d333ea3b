import numpy as np
import torch

from model import rotations as R
from model import torch_kinematics as TK
from model.kinematics import forward_kinematics, local_from_global_rotations
from model.skeleton import BANDAI_JOINTS, bandai_skeleton, bandai_tpose_rotations

rng = np.random.default_rng(1)


def test_bandai_skeleton():
    sk = bandai_skeleton()
    assert sk.names == BANDAI_JOINTS
    assert sk.parents[sk.index("Toes_R")] == sk.index("Foot_R")
    assert 0.85 < sk.rest_positions()[1, 1] < 1.0  # pelvis height in rest


def test_tpose_reference_is_a_tpose():
    sk = bandai_skeleton()
    g_pos, _ = forward_kinematics(sk.parents, sk.offsets, bandai_tpose_rotations())
    p = {n: g_pos[i] for i, n in enumerate(sk.names)}
    unit = lambda v: v / np.linalg.norm(v)
    np.testing.assert_allclose(unit(p["Head"] - p["Hips"]), [0, 1, 0], atol=0.05)
    np.testing.assert_allclose(unit(p["Hand_L"] - p["UpperArm_L"]), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(unit(p["Hand_R"] - p["UpperArm_R"]), [-1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(unit(p["Foot_L"] - p["UpperLeg_L"]), [0, -1, 0], atol=1e-6)
    np.testing.assert_allclose(unit(p["Toes_R"] - p["Foot_R"]), [0, 0, 1], atol=1e-6)
    assert p["UpperLeg_L"][0] > p["UpperLeg_R"][0]  # left is +x when facing +z


def test_local_global_round_trip():
    sk = bandai_skeleton()
    l_rot = R.quat_normalize(rng.normal(size=(5, sk.n_joints, 4)))
    _, g_rot = forward_kinematics(sk.parents, np.broadcast_to(sk.offsets, (5, sk.n_joints, 3)), l_rot)
    back = local_from_global_rotations(sk.parents, g_rot)
    np.testing.assert_allclose(R.quat_canonical(back), R.quat_canonical(l_rot), atol=1e-9)


def test_torch_twin_agrees_with_numpy():
    sk = bandai_skeleton()
    l_rot = R.quat_normalize(rng.normal(size=(7, sk.n_joints, 4)))
    l_trans = np.broadcast_to(sk.offsets, (7, sk.n_joints, 3)).copy()
    l_trans[:, 0] = rng.normal(size=(7, 3))
    g_pos, g_rot = forward_kinematics(sk.parents, l_trans, l_rot)
    mats = TK.matrix_from_quat(torch.from_numpy(l_rot))
    np.testing.assert_allclose(mats.numpy(), R.matrix_from_quat(l_rot), atol=1e-12)
    d6 = TK.sixd_from_matrix(mats)
    np.testing.assert_allclose(d6.numpy(), R.sixd_from_matrix(R.matrix_from_quat(l_rot)), atol=1e-12)
    np.testing.assert_allclose(TK.matrix_from_sixd(d6 * 1.7).numpy(), mats.numpy(), atol=1e-9)
    t_pos, t_mat = TK.forward_kinematics(sk.parents.tolist(), torch.from_numpy(l_trans), mats)
    np.testing.assert_allclose(t_pos.numpy(), g_pos, atol=1e-9)
    np.testing.assert_allclose(t_mat.numpy(), R.matrix_from_quat(g_rot), atol=1e-9)


def test_torch_sixd_gradcheck():
    x = torch.randn(3, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(TK.matrix_from_sixd, (x,))


def test_tpose_keeps_the_standing_twist():
    """The T-pose differs from a natural standing pose by swings only: no bone turns about itself."""
    from model.skeleton import standing_rotations

    sk = bandai_skeleton()
    _, g_t = forward_kinematics(sk.parents, sk.offsets, bandai_tpose_rotations())
    _, g_s = forward_kinematics(sk.parents, sk.offsets, standing_rotations())
    for name in ("Spine", "Chest", "UpperArm_R", "LowerArm_L", "UpperLeg_R", "LowerLeg_L"):
        j = sk.index(name)
        child = [c for c in sk.children(j)][0]
        bone = sk.offsets[child] / np.linalg.norm(sk.offsets[child])
        delta = R.quat_mul(g_t[j], R.quat_inv(g_s[j]))  # world-frame rotation standing -> T-pose
        # the swing that takes the standing bone to the T-pose bone accounts for all of delta
        swing = R.quat_between(R.quat_apply(g_s[j], bone), R.quat_apply(g_t[j], bone))
        assert np.degrees(R.quat_angle(delta, swing)) < 1e-3, name


def test_float_positions_agree_with_forward_kinematics():
    from model.kinematics import fk_positions_from_matrices, fk_positions_quats_floats, fk_tree
    from model.rotations import matrix_from_quat, quat_from_axis_angle
    from model.skeleton import bandai_skeleton

    sk = bandai_skeleton()
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = quat_from_axis_angle(rng.normal(size=(sk.n_joints, 3)))
        l_trans = sk.offsets + rng.normal(size=sk.offsets.shape) * 0.05
        expected, _ = forward_kinematics(sk.parents, l_trans, q)
        got = fk_positions_from_matrices(sk.parents, l_trans, matrix_from_quat(q))
        np.testing.assert_allclose(got, expected, atol=1e-12)
        got = fk_positions_quats_floats(fk_tree(sk.parents), l_trans.tolist(), q.tolist())
        np.testing.assert_allclose(got, expected, atol=1e-12)
