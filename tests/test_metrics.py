"""The paper's metrics on hand-made cases with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.kinematics import forward_kinematics
from model.metrics import (
    PAPER_ROWS,
    MetricAccumulator,
    basis_angle_error,
    compute_metrics,
    format_table,
    plot_per_joint,
    stack_frames,
)
from model.rotations import matrix_from_quat, quat_from_axis_angle, quat_identity, quat_mul
from model.skeleton import bandai_skeleton, bandai_tpose_rotations

SK = bandai_skeleton()
J = SK.n_joints
HIPS = SK.index("Hips")


def _motion(F=12, seed=0):
    """A smooth random motion: rotations wander, the pelvis walks along x."""
    rng = np.random.default_rng(seed)
    t = np.arange(F)[:, None, None] / 20.0
    aa = 0.3 * np.sin(2 * np.pi * (0.5 + rng.uniform(size=(1, J, 3))) * t + rng.uniform(0, 6, size=(1, J, 3)))
    rot = quat_mul(bandai_tpose_rotations()[None], quat_from_axis_angle(aa))  # (F, J, 4)
    rot[:, 0] = quat_identity()
    root = np.stack([1.2 * t[:, 0, 0], 0.9 + 0.0 * t[:, 0, 0], 3.0 + 0.0 * t[:, 0, 0]], axis=-1)  # (F, 3)
    l_trans = np.broadcast_to(SK.offsets, (F, J, 3)).copy()
    l_trans[:, HIPS] = root
    pos, _ = forward_kinematics(SK.parents, l_trans, rot)
    contacts = np.zeros((F, 2))
    contacts[: F // 2, 0] = 1.0
    contacts[F // 3 :, 1] = 1.0
    return {"positions": pos, "rotations": rot, "root_positions": root, "contacts": contacts}


def _copy(d):
    return {k: np.array(v) for k, v in d.items()}


def test_identical_motion_scores_zero():
    gt = _motion()
    m = compute_metrics(_copy(gt), gt)
    for key in ("joint_pos_cm", "joint_rot_deg", "joint_lin_vel_cm", "joint_ang_vel_deg", "pelvis_pos_cm",
                "pelvis_rot_deg", "pelvis_lin_vel_cm", "pelvis_ang_vel_deg"):
        assert m[key] == pytest.approx(0.0, abs=1e-4), key
    assert m["contact_acc_pct"] == 100.0
    assert m["jitter"] == pytest.approx(m["jitter_gt"]) and m["jitter_ratio"] == pytest.approx(1.0)
    assert m["n_frames"] == 12
    json.dumps(m)  # plain types, for --json


def test_global_translation_moves_only_the_pelvis_error():
    gt = _motion()
    pred = _copy(gt)
    pred["positions"] = pred["positions"] + np.array([0.1, 0.0, 0.0])  # 10 cm everywhere
    pred["root_positions"] = pred["root_positions"] + np.array([0.0, 0.06, 0.08])  # 10 cm
    m = compute_metrics(pred, gt)
    assert m["joint_pos_cm"] == pytest.approx(0.0, abs=1e-9)  # the root is fixed
    assert m["pelvis_pos_cm"] == pytest.approx(10.0)
    assert m["pelvis_lin_vel_cm"] == pytest.approx(0.0, abs=1e-9)


def test_one_joint_offset_by_10cm():
    gt = _motion()
    pred = _copy(gt)
    j = SK.index("Hand_L")
    pred["positions"][:, j] += np.array([0.0, 0.0, 0.1])
    m = compute_metrics(pred, gt)
    assert m["joint_pos_cm"] == pytest.approx(10.0 / 20)  # 20 joints in the set
    pj = dict(zip(m["per_joint"]["names"], m["per_joint"]["pos_cm"], strict=True))
    assert pj["Hand_L"] == pytest.approx(10.0)
    assert pj["Head"] == pytest.approx(0.0)
    assert "Hips" not in pj and "joint_Root" not in pj
    # all 20 joints off by 10 cm (the pelvis stays): 10 cm
    pred = _copy(gt)
    pred["positions"][:, 2:] += np.array([0.06, -0.08, 0.0])
    assert compute_metrics(pred, gt)["joint_pos_cm"] == pytest.approx(10.0)


def test_basis_angle_error_known_cases():
    I = np.eye(3)
    rz = matrix_from_quat(quat_from_axis_angle(np.array([0, 0, np.pi / 2])))
    rx = matrix_from_quat(quat_from_axis_angle(np.array([np.pi / 2, 0, 0])))
    assert np.degrees(basis_angle_error(rz, I)) == pytest.approx(90.0)  # x->y: 90, y->-x: 90
    assert np.degrees(basis_angle_error(rx, I)) == pytest.approx(45.0)  # x stays, y->z: 90
    r30 = matrix_from_quat(quat_from_axis_angle(np.array([0, 0, np.radians(30)])))
    assert np.degrees(basis_angle_error(r30, I)) == pytest.approx(30.0)


def test_rotation_error_90_about_z_on_every_joint():
    gt = _motion()
    pred = _copy(gt)
    q = quat_from_axis_angle(np.array([0.0, 0.0, np.pi / 2]))
    pred["rotations"][:, 1:] = quat_mul(pred["rotations"][:, 1:], q)  # each joint's frame turned about its z
    m = compute_metrics(pred, gt)
    assert m["joint_rot_deg"] == pytest.approx(90.0)
    assert m["pelvis_rot_deg"] == pytest.approx(90.0)
    # a constant right-hand offset leaves W = R[t] R[t-1]^T unchanged
    assert m["joint_ang_vel_deg"] == pytest.approx(0.0, abs=1e-4)
    # pelvis only: the joint error is untouched
    pred = _copy(gt)
    pred["rotations"][:, HIPS] = quat_mul(pred["rotations"][:, HIPS], q)
    m = compute_metrics(pred, gt)
    assert m["joint_rot_deg"] == pytest.approx(0.0, abs=1e-4)
    assert m["pelvis_rot_deg"] == pytest.approx(90.0)


def test_velocity_errors():
    F = 10
    gt = _motion(F)
    pred = _copy(gt)
    # a joint that drifts 1 cm per frame away from the truth: velocity error 1 cm/frame
    # (in the pelvis' frame, where the authors' metric measures positions)
    j = SK.index("Hand_R")
    r_pelvis = matrix_from_quat(quat_mul(gt["rotations"][:, 0], gt["rotations"][:, HIPS]))  # (F, 3, 3)
    pred["positions"][:, j] += np.einsum("fab,fb->fa", r_pelvis, np.arange(F)[:, None] * np.array([0.01, 0.0, 0.0]))
    m = compute_metrics(pred, gt)
    assert m["joint_lin_vel_cm"] == pytest.approx(1.0 / 20)
    # a still pelvis predicted spinning 2° a frame about z: W_pred = Rz(2°), W_gt = I -> 2°
    gt["rotations"][:, HIPS] = gt["rotations"][0, HIPS]
    pred = _copy(gt)
    spin = quat_from_axis_angle(np.arange(F)[:, None] * np.array([0.0, 0.0, np.radians(2.0)]))
    pred["rotations"][:, HIPS] = quat_mul(spin, pred["rotations"][:, HIPS])
    m = compute_metrics(pred, gt)
    assert m["pelvis_ang_vel_deg"] == pytest.approx(2.0)


def test_angular_velocity_error_agrees_with_a_naive_loop():
    F = 10
    gt, pred = _motion(F, 3), _motion(F, 4)
    m = compute_metrics(pred, gt)
    r_p, r_g = matrix_from_quat(pred["rotations"]), matrix_from_quat(gt["rotations"])
    naive = []
    for t in range(1, F):
        for j in range(2, J):
            wp, wg = r_p[t, j] @ r_p[t - 1, j].T, r_g[t, j] @ r_g[t - 1, j].T
            ax = np.degrees(np.arccos(np.clip(wp[:, 0] @ wg[:, 0], -1, 1)))
            ay = np.degrees(np.arccos(np.clip(wp[:, 1] @ wg[:, 1], -1, 1)))
            naive.append((ax + ay) / 2)
    assert m["joint_ang_vel_deg"] == pytest.approx(np.mean(naive), rel=1e-6)


def test_jitter_zero_for_constant_velocity_and_known_for_a_cubic():
    F = 15
    gt = _motion(F)
    # constant velocity in the pelvis frame: every joint moves linearly, third difference 0
    lin = _copy(gt)
    lin["rotations"][:, HIPS] = gt["rotations"][0, HIPS]  # a pelvis frame that does not turn
    t = np.arange(F)[:, None, None]
    lin["positions"] = gt["positions"][:1] + t * np.linspace(0.0, 0.02, J)[None, :, None]
    lin["positions"][:, HIPS] = gt["positions"][0, HIPS] + 0.0 * t[:, 0]
    m = compute_metrics(lin, gt)
    assert m["jitter"] == pytest.approx(0.0, abs=1e-6)
    # x = a t^3 (t in frames) has third difference 6a per frame^3 -> 6a * 20^3 m/s^3
    cub = _copy(lin)
    cub["positions"] = cub["positions"] + (1e-4 * t**3) * np.array([1.0, 0.0, 0.0])
    cub["positions"][:, HIPS] = lin["positions"][:, HIPS]
    m = compute_metrics(cub, gt)
    assert m["jitter"] == pytest.approx(6e-4 * 20**3)


def test_contact_accuracy_and_foot_sliding():
    F = 10
    gt = _motion(F)
    gt["contacts"] = np.ones((F, 2))
    gt["positions"][:, SK.index("Foot_L")] = np.array([0.1, 0.08, 3.0])  # truly planted
    gt["positions"][:, SK.index("Foot_R")] = np.array([-0.1, 0.08, 3.0])
    pred = _copy(gt)
    pred["contacts"] = np.full((F, 2), 0.9)
    pred["contacts"][:5, 1] = 0.2  # 5 of 20 wrong
    pred["positions"][:, SK.index("Foot_L")] += np.arange(F)[:, None] * np.array([0.03, 0.05, 0.04])  # 5 cm/frame
    m = compute_metrics(pred, gt)
    assert m["contact_acc_pct"] == pytest.approx(75.0)
    assert m["foot_slide_cm"] == pytest.approx(5.0 / 2)  # left slides 5 cm horizontally, right 0
    assert m["foot_slide_gt_cm"] == pytest.approx(0.0)
    # with the predicted contacts the right foot counts only from frame 5 on
    assert m["foot_slide_pred_contact_cm"] == pytest.approx(5.0 * 9 / (9 + 4))


def test_invalid_frames_are_left_out():
    F = 12
    gt = _motion(F)
    pred = _copy(gt)
    pred["positions"][5] += 1.0  # a wild frame ...
    pred["root_positions"][5] += 1.0
    gt["positions"][5] = np.nan  # ... where the ground truth is empty
    m = compute_metrics(pred, gt)
    assert m["n_frames"] == F - 1
    assert m["joint_pos_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["pelvis_pos_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["joint_lin_vel_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["jitter"] == pytest.approx(m["jitter_gt"])


def test_pooling_weights_by_terms():
    a, b = _motion(10, 1), _motion(30, 2)
    pa, pb = _copy(a), _copy(b)
    pa["root_positions"] = pa["root_positions"] + np.array([0.1, 0, 0])  # 10 cm over 10 frames
    acc = MetricAccumulator()
    acc.add(pa, a)
    acc.add(pb, b)
    r = acc.result()
    assert r["pelvis_pos_cm"] == pytest.approx(10.0 * 10 / 40)
    assert r["n_sequences"] == 2 and r["n_frames"] == 40


def test_bad_inputs_name_the_problem():
    gt = _motion()
    with pytest.raises(KeyError, match="rotations"):
        compute_metrics({"positions": gt["positions"]}, gt)
    bad = _copy(gt)
    bad["rotations"] = bad["rotations"][:, :5]
    with pytest.raises(ValueError, match="rotations shape"):
        compute_metrics(bad, gt)
    bad = _copy(gt)
    bad["positions"][3, 4] = np.nan
    with pytest.raises(ValueError, match=r"positions not finite at frames \[3\]"):
        compute_metrics(bad, gt)
    with pytest.raises(ValueError, match="frames"):
        compute_metrics({k: v[:5] for k, v in gt.items()}, gt)


def test_table_and_plot(tmp_path):
    gt = _motion()
    pred = _copy(gt)
    pred["positions"][:, 5] += 0.02
    rows = {"ours": compute_metrics(pred, gt), "baseline": compute_metrics(_copy(gt), gt)}
    text = format_table(rows)
    lines = text.splitlines()
    for name in list(PAPER_ROWS) + ["GT (ours)", "ours", "baseline"]:
        assert any(line.startswith(name) for line in lines), name
    movin = next(line for line in lines if line.startswith("MOVIN (paper"))
    assert "6.21" in movin and "94.28" in movin and "871.53" in movin
    ours = next(line for line in lines if line.startswith("ours "))
    assert f"{rows['ours']['joint_pos_cm']:.2f}" in ours
    path = plot_per_joint(rows, tmp_path / "per_joint.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="per_joint"):
        plot_per_joint({"x": {}}, tmp_path / "none.png")


def test_stack_frames_round_trips_pose_frames():
    from model.runtime import PoseFrame

    gt = _motion(6)
    frames = [PoseFrame(root_position=gt["root_positions"][t], rotations=gt["rotations"][t], offsets=SK.offsets,
                        contacts=gt["contacts"][t], positions=gt["positions"][t]) for t in range(6)]
    stacked = stack_frames(frames)
    for key in ("positions", "rotations", "root_positions", "contacts"):
        np.testing.assert_array_equal(stacked[key], gt[key])
    with pytest.raises(ValueError, match="no frames"):
        stack_frames([])


def test_joint_position_error_ignores_the_facing_as_the_authors_code_does():
    """MJPE sets the pelvis' whole world transform to identity (fix_root=True in the authors'
    evaluation): a prediction turned 90° about the vertical scores 0 there and only in MJPE-h."""
    gt = _motion()
    pred = _copy(gt)
    yaw = quat_from_axis_angle(np.array([0.0, np.pi / 2, 0.0]))
    pred["rotations"][:, HIPS] = quat_mul(yaw[None], gt["rotations"][:, HIPS])
    pos, _ = forward_kinematics(SK.parents, _l_trans(gt), pred["rotations"])
    pred["positions"] = pos
    m = compute_metrics(pred, gt)
    assert m["joint_pos_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["joint_pos_heading_cm"] > 10.0
    assert m["joint_lin_vel_cm"] == pytest.approx(0.0, abs=1e-9)
    assert m["pelvis_rot_deg"] > 30.0  # the facing is wrong, and the pelvis' own error says so
    # and a bent elbow counts in both
    pred2 = _copy(gt)
    pred2["positions"][:, SK.index("Hand_L")] += np.array([0.0, 0.1, 0.0])
    m2 = compute_metrics(pred2, gt)
    assert m2["joint_pos_cm"] == pytest.approx(0.5) and m2["joint_pos_heading_cm"] == pytest.approx(0.5)


def _l_trans(d):
    F = len(d["positions"])
    l_trans = np.broadcast_to(SK.offsets, (F, J, 3)).copy()
    l_trans[:, HIPS] = d["root_positions"]
    return l_trans


def test_bone_length_error_of_the_streamed_skeleton():
    gt = _motion()
    pred = _copy(gt)
    gt["offsets"] = SK.offsets
    pred["offsets"] = SK.offsets * 1.1  # every bone 10 % long
    m = compute_metrics(pred, gt)
    assert m["bone_length_pct"] == pytest.approx(10.0)
    del pred["offsets"]
    assert "bone_length_pct" not in compute_metrics(pred, gt)
