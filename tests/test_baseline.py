"""The non-learned point-fit baseline on synthetic clouds of a known body."""

from __future__ import annotations

import numpy as np
import pytest

from model.baseline import PointFitBaseline, facing_yaw, mean_pose, neutral_rotations
from model.kinematics import forward_kinematics
from model.rotations import quat_angle, quat_from_axis_angle, quat_mul
from model.skeleton import bandai_skeleton

SK = bandai_skeleton()
HIPS = SK.index("Hips")
RADII = {"Spine": 0.13, "Chest": 0.14, "Neck": 0.05, "UpperLeg": 0.07, "LowerLeg": 0.05, "Foot": 0.04,
         "UpperArm": 0.045, "LowerArm": 0.04, "Shoulder": 0.05, "Hips": 0.12, "Toes": 0.03}


def _body_points(positions, rng, sensor=np.array([0.0, 1.0, 0.0]), n=2000):
    """Points on capsules around the bones and a head sphere, only the half facing the sensor."""
    pts = []
    for j, p in enumerate(SK.parents):
        if p <= 0:
            continue
        key = SK.names[p].split("_")[0]
        r = RADII.get(key)
        if r is None:
            continue
        a, b = positions[p], positions[j]
        t = rng.uniform(size=(n // 20, 1))
        axis = a + t * (b - a)
        d = rng.normal(size=(n // 20, 3))
        bone = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        d -= (d @ bone)[:, None] * bone
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts.append(axis + r * d)
    head = positions[SK.index("Head")] + np.array([0.0, 0.1, 0.02])
    d = rng.normal(size=(n // 10, 3))
    pts.append(head + 0.095 * d / np.linalg.norm(d, axis=1, keepdims=True))
    pts = np.concatenate(pts)
    centre_line = positions[HIPS] * np.array([1, 0, 1])
    outward = (pts - centre_line) * np.array([1, 0, 1])
    facing = np.sum(outward * (sensor - pts), axis=1) > 0
    pts = pts[facing & (pts[:, 1] > 0.0)]
    return pts


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _sample(pts, rng, n=256):
    sampled = np.zeros((n, 3))
    valid = np.zeros(n, bool)
    pick = rng.choice(len(pts), size=min(n, len(pts)), replace=False)
    sampled[: len(pick)] = pts[pick]
    valid[: len(pick)] = True
    return sampled, valid


def _posed(scale, root_xz, yaw, pose=None, lift_left=0.0):
    bl = PointFitBaseline()
    pose = bl.pose if pose is None else pose
    rot = pose.copy()
    rot[HIPS] = quat_mul(quat_from_axis_angle(np.array([0.0, yaw, 0.0])), pose[HIPS])
    l_trans = SK.offsets * scale
    l_trans[HIPS] = [root_xz[0], bl.hips_height * scale, root_xz[1]]
    pos, _ = forward_kinematics(SK.parents, l_trans, rot)
    if lift_left:
        for name in ("Foot_L", "Toes_L"):
            pos[SK.index(name)] += np.array([0.0, lift_left, 0.0])
        pos[SK.index("LowerLeg_L")] += np.array([0.0, 0.5 * lift_left, 0.05])
    return pos


def test_standing_person_is_found_sized_and_planted():
    rng = np.random.default_rng(0)
    bl = PointFitBaseline()
    scale, xz = 0.95, np.array([0.4, 3.0])
    truth = _posed(scale, xz, np.pi)  # facing the sensor at the origin
    for _ in range(10):
        out = bl.step(*_sample(_body_points(truth, rng), rng))
    # The push from the visible surface to the pelvis is set for the simulator's body, not this
    # cylinder body: 10 cm here, and the slow test below checks it on simulated sessions.
    assert np.linalg.norm(out.root_position[[0, 2]] - xz) < 0.10
    assert abs(out.root_position[1] - truth[HIPS, 1]) < 0.06
    assert out.offsets[SK.index("LowerLeg_L")] == pytest.approx(SK.offsets[SK.index("LowerLeg_L")] * scale, rel=0.07)
    assert np.all(out.contacts > 0.5)
    to_sensor = np.arctan2(-xz[0], -xz[1])  # standing still: assumed to face the sensor
    assert abs(_wrap(float(facing_yaw(SK, out.rotations[HIPS])) - to_sensor)) < 0.02
    l_trans = out.offsets.copy()
    l_trans[HIPS] = out.root_position
    np.testing.assert_allclose(forward_kinematics(SK.parents, l_trans, out.rotations)[0], out.positions, atol=1e-9)
    feet = out.positions[[SK.index("Foot_L"), SK.index("Foot_R")]]
    assert np.all(np.abs(feet[:, 1] - bl.ankle_height * scale) < 0.04)  # ankles over the floor


@pytest.mark.parametrize("lift", [0.15, 0.3])  # still among the low points / above them
def test_lifted_foot_loses_contact(lift):
    rng = np.random.default_rng(1)
    bl = PointFitBaseline()
    xz = np.array([-0.3, 2.5])
    for _ in range(5):
        bl.step(*_sample(_body_points(_posed(1.0, xz, np.pi), rng), rng))
    for _ in range(3):
        out = bl.step(*_sample(_body_points(_posed(1.0, xz, np.pi, lift_left=lift), rng), rng))
    assert out.contacts[0] < 0.5 < out.contacts[1]
    if lift < 0.2:
        assert out.positions[SK.index("Foot_L"), 1] > out.positions[SK.index("Foot_R"), 1] + 0.04


def test_heading_follows_walking_direction():
    rng = np.random.default_rng(2)
    bl = PointFitBaseline()
    for t in range(30):
        xz = np.array([-0.8 + 0.06 * t, 3.0])  # 1.2 m/s along +x
        out = bl.step(*_sample(_body_points(_posed(1.0, xz, np.pi / 2), rng), rng))
    yaw = float(facing_yaw(SK, out.rotations[HIPS]))
    assert abs(_wrap(yaw - np.pi / 2)) < np.radians(20)


def test_empty_frames_repeat_and_stay_finite():
    bl = PointFitBaseline()
    out = bl.step(np.zeros((256, 3)), np.zeros(256, bool))  # nothing seen yet: neutral, finite
    assert np.all(np.isfinite(out.positions)) and out.positions.shape == (SK.n_joints, 3)
    rng = np.random.default_rng(3)
    seen = bl.step(*_sample(_body_points(_posed(1.0, [0.0, 3.0], np.pi), rng), rng))
    again = bl.step(np.full((256, 3), np.nan), np.ones(256, bool))
    np.testing.assert_array_equal(again.positions, seen.positions)
    with pytest.raises(ValueError, match="sampled"):
        bl.step(np.zeros((256, 2)), np.zeros(256, bool))
    with pytest.raises(ValueError, match="pose"):
        PointFitBaseline(pose=np.zeros((3, 4)))


def test_reset_forgets_the_body():
    rng = np.random.default_rng(4)
    bl = PointFitBaseline()
    for _ in range(5):
        bl.step(*_sample(_body_points(_posed(1.1, [0.0, 3.0], np.pi), rng), rng))
    bl.reset()
    out = bl.step(*_sample(_body_points(_posed(0.9, [1.0, 4.0], np.pi), rng), rng))
    assert out.offsets[2, 0] == pytest.approx(SK.offsets[2, 0] * 0.9, rel=0.07)
    assert np.linalg.norm(out.root_position[[0, 2]] - [1.0, 4.0]) < 0.10


def test_mean_pose_removes_heading_and_averages():
    rng = np.random.default_rng(5)
    pose = neutral_rotations(SK)
    F = 50
    rot = np.repeat(pose[None], F, axis=0)
    yaw = rng.uniform(-np.pi, np.pi, size=F)
    rot[:, HIPS] = quat_mul(quat_from_axis_angle(yaw[:, None] * np.array([0.0, 1.0, 0.0])), pose[HIPS])
    rot[::2] *= -1  # either sign of each quaternion
    m = mean_pose(rot, SK)
    assert np.max(quat_angle(m, pose)) < 1e-3  # radians; averaging quaternions in float64
    # symmetric wobble of one joint averages out
    wob = rot.copy()
    j = SK.index("LowerArm_L")
    sign = np.where(np.arange(F) % 2, 1.0, -1.0)[:, None]
    wob[:, j] = quat_mul(rot[:, j], quat_from_axis_angle(np.array([0.0, 0.0, 0.2]) * sign))
    assert quat_angle(mean_pose([wob[:25], wob[25:]], SK)[j], pose[j]) < 1e-6
    with pytest.raises(ValueError, match="rotations shape"):
        mean_pose(np.zeros((4, 3, 4)), SK)


@pytest.mark.slow
@pytest.mark.dataset
def test_baseline_on_a_simulated_session(shared_clips):
    """The whole live path on a simulated walk: the baseline finds the person and is scored."""
    from evaluation.dataset import calibrate_and_segment, to_calibrated_world
    from model.config import MovinConfig
    from model.metrics import compute_metrics
    from sim.session import simulate_session

    clip = next(c for c in shared_clips if "walk_normal" in c.name)
    session = simulate_session(clip, seed=3, empty_frames=8, body="random")
    frames = calibrate_and_segment(session, MovinConfig())
    E = int(session["empty_frames"])
    root, rot = to_calibrated_world(frames.T_cal_clip, session["gt_root_positions"][E:], session["gt_rotations"][E:])
    l_trans = np.broadcast_to(session["gt_offsets"], rot.shape[:2] + (3,)).copy()
    l_trans[:, HIPS] = root
    gt = {"positions": forward_kinematics(SK.parents, l_trans, rot)[0], "rotations": rot, "root_positions": root,
          "contacts": session["gt_contacts"][E:].astype(float)}
    bl = PointFitBaseline()
    out = [bl.step(s, v) for s, v in zip(frames.sampled, frames.valid, strict=True)]
    pred = {"positions": np.stack([f.positions for f in out]), "rotations": np.stack([f.rotations for f in out]),
            "root_positions": np.stack([f.root_position for f in out]), "contacts": np.stack([f.contacts for f in out])}
    m = compute_metrics(pred, gt)
    assert m["pelvis_pos_cm"] < 15.0, m["pelvis_pos_cm"]
    assert m["joint_pos_cm"] < 30.0, m["joint_pos_cm"]
    assert np.isfinite(m["jitter"]) and m["n_frames"] == len(root)
