"""Two-bone leg IK and the foot-contact post-process."""

from __future__ import annotations

import numpy as np
import pytest

from model.ik import FootContactIK, LegChain, leg_reach, two_bone_ik
from model.kinematics import forward_kinematics
from model.rotations import quat_angle, quat_apply, quat_between, quat_from_axis_angle, quat_mul, quat_normalize
from model.runtime import PoseFrame
from model.skeleton import bandai_skeleton, bandai_tpose_rotations

SK = bandai_skeleton()
LEG_L = LegChain.from_skeleton(SK, "L")
LEG_R = LegChain.from_skeleton(SK, "R")


def _fk(root, rotations, offsets=SK.offsets):
    l_trans = offsets.copy()
    l_trans[1] = root
    return forward_kinematics(SK.parents, l_trans, rotations)


def _standing(knee_bend=0.3):
    """T-pose rotations with both knees bent by `knee_bend` radians (shins back)."""
    rot = bandai_tpose_rotations().copy()
    g_pos, g_rot = _fk(np.zeros(3), rot)
    for side in ("L", "R"):
        leg = LegChain.from_skeleton(SK, side)
        # bend: thigh forward about world x, shin back twice as much (knee forward, foot under)
        bend_thigh = quat_from_axis_angle(np.array([-knee_bend, 0.0, 0.0]))
        bend_shin = quat_from_axis_angle(np.array([knee_bend, 0.0, 0.0]))
        g_up = quat_mul(bend_thigh, g_rot[leg.upper])
        g_low = quat_mul(bend_shin, g_rot[leg.lower])
        rot[leg.upper] = quat_mul(_inv(g_rot[SK.parents[leg.upper]]), g_up)
        rot[leg.lower] = quat_mul(_inv(g_up), g_low)
        rot[leg.foot] = quat_mul(_inv(g_low), g_rot[leg.foot])
    return rot


def _inv(q):
    return np.concatenate([-q[:3], q[3:]])


def _frame(root, rot, contacts):
    pos, _ = _fk(root, rot)
    return PoseFrame(root_position=np.asarray(root, float), rotations=rot, offsets=SK.offsets.copy(),
                     contacts=np.asarray(contacts, float), positions=pos)


def _leg(rot, root=np.zeros(3)):
    g_pos, g_rot = _fk(root, rot)
    return g_pos, g_rot


def _solve_and_place(rot, target, pole=None):
    g_pos, g_rot = _leg(rot)
    a, b, c = g_pos[LEG_L.upper], g_pos[LEG_L.lower], g_pos[LEG_L.foot]
    hip_rot, knee_rot = two_bone_ik(a, b, c, g_rot[LEG_L.upper], g_rot[LEG_L.lower], target, pole)
    knee = a + quat_apply(hip_rot, SK.offsets[LEG_L.lower])
    foot = knee + quat_apply(knee_rot, SK.offsets[LEG_L.foot])
    return a, knee, foot, hip_rot, knee_rot


def test_reaches_reachable_targets():
    rng = np.random.default_rng(0)
    rot = _standing(0.4)
    g_pos, _ = _leg(rot)
    hip = g_pos[LEG_L.upper]
    reach = leg_reach(SK)
    for _ in range(200):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        target = hip + d * rng.uniform(0.15, 0.97) * reach
        pole = hip + rng.normal(size=3)
        _, knee, foot, *_ = _solve_and_place(rot, target, pole)
        assert np.linalg.norm(foot - target) < 1e-6
        assert abs(np.linalg.norm(knee - hip) - np.linalg.norm(SK.offsets[LEG_L.lower])) < 1e-9


def test_knee_points_at_pole():
    rot = _standing(0.4)
    g_pos, _ = _leg(rot)
    hip = g_pos[LEG_L.upper]
    target = hip + np.array([0.05, -0.6, 0.1])
    for pole_dir in (np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([-0.3, 0, -1.0])):
        a, knee, foot, *_ = _solve_and_place(rot, target, hip + pole_dir + np.array([0, -0.3, 0]))
        line = (target - a) / np.linalg.norm(target - a)
        k = (knee - a) - np.dot(knee - a, line) * line
        p = (pole_dir + np.array([0, -0.3, 0])) - np.dot(pole_dir + np.array([0, -0.3, 0]), line) * line
        cos = np.dot(k, p) / np.linalg.norm(k) / np.linalg.norm(p)
        assert cos > 1 - 1e-9
        assert np.linalg.norm(foot - target) < 1e-6


def test_unreachable_targets_stretch_and_stay_finite():
    rot = _standing(0.4)
    g_pos, _ = _leg(rot)
    hip = g_pos[LEG_L.upper]
    reach = leg_reach(SK)
    for target in (hip + np.array([0.3, -5.0, 1.0]), hip + np.array([0.0, 0.0, 1e3]), hip.copy(), hip + 1e-4):
        a, knee, foot, hip_rot, knee_rot = _solve_and_place(rot, target)
        assert np.all(np.isfinite(hip_rot)) and np.all(np.isfinite(knee_rot)) and np.all(np.isfinite(foot))
        if np.linalg.norm(target - hip) > reach:
            assert np.linalg.norm(foot - a) == pytest.approx(reach, abs=1e-5)  # fully extended
            direction = (target - a) / np.linalg.norm(target - a)
            assert np.dot((foot - a) / np.linalg.norm(foot - a), direction) > 1 - 1e-9  # toward it


def test_straight_leg_bends_toward_pole():
    rot = bandai_tpose_rotations().copy()  # legs straight down
    g_pos, _ = _leg(rot)
    hip = g_pos[LEG_L.upper]
    target = g_pos[LEG_L.foot] + np.array([0.0, 0.2, 0.0])  # straight up: the knee must pick a side
    a, knee, foot, *_ = _solve_and_place(rot, target, pole=g_pos[LEG_L.lower] + np.array([0, 0, 1.0]))
    assert np.linalg.norm(foot - target) < 1e-6
    assert knee[2] - hip[2] > 0.05  # bends forward (+z)


def test_bad_input_names_it():
    with pytest.raises(ValueError, match="non-finite"):
        two_bone_ik(np.zeros(3), np.array([0, -0.4, 0]), np.array([0, -0.8, 0]), np.array([0, 0, 0, 1.0]),
                    np.array([0, 0, 0, 1.0]), np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="bone lengths"):
        two_bone_ik(np.zeros(3), np.zeros(3), np.array([0, -0.8, 0]), np.array([0, 0, 0, 1.0]),
                    np.array([0, 0, 0, 1.0]), np.array([0, -0.5, 0]))
    with pytest.raises(ValueError, match="blend"):
        FootContactIK(SK, blend=1.5)


def test_no_change_without_contact():
    ik = FootContactIK(SK)
    rot = _standing(0.3)
    for t in range(5):
        f = _frame(np.array([0.01 * t, 0.9, 0.0]), rot, [0.2, 0.49])
        out = ik.apply(f)
        np.testing.assert_array_equal(out.rotations, f.rotations)
        np.testing.assert_allclose(out.positions, f.positions, atol=1e-12)


def test_onset_keeps_prediction_then_locks():
    ik = FootContactIK(SK, blend=0.0, max_correction=0.1)
    rot = _standing(0.3)
    f0 = _frame(np.array([0.0, 0.88, 0.0]), rot, [1.0, 0.0])
    out0 = ik.apply(f0)
    np.testing.assert_allclose(out0.positions, f0.positions, atol=1e-12)  # onset: target = prediction
    f1 = _frame(np.array([0.03, 0.88, 0.02]), rot, [1.0, 0.0])
    out1 = ik.apply(f1)
    foot = LEG_L.foot
    np.testing.assert_allclose(out1.positions[foot], out0.positions[foot], atol=1e-6)  # blend 0: pinned
    np.testing.assert_allclose(out1.positions[SK.index("Foot_R")], f1.positions[SK.index("Foot_R")], atol=1e-12)
    # the foot keeps its predicted global rotation, so the toes keep their offset from the ankle
    _, g_rot_in = _fk(f1.root_position, f1.rotations)
    _, g_rot_out = _fk(out1.root_position, out1.rotations)
    assert quat_angle(g_rot_in[foot], g_rot_out[foot]) < 1e-6
    pos_out, _ = _fk(out1.root_position, out1.rotations)
    np.testing.assert_allclose(pos_out, out1.positions, atol=1e-9)  # returned positions are FK of rotations


def test_blend_interpolates_between_previous_and_prediction():
    ik = FootContactIK(SK, blend=0.25)
    rot = _standing(0.3)
    out0 = ik.apply(_frame(np.array([0.0, 0.88, 0.0]), rot, [0.9, 0.9]))
    f1 = _frame(np.array([0.04, 0.88, 0.0]), rot, [0.9, 0.9])
    out1 = ik.apply(f1)
    for side in ("L", "R"):
        j = SK.index(f"Foot_{side}")
        expected = 0.75 * out0.positions[j] + 0.25 * f1.positions[j]
        np.testing.assert_allclose(out1.positions[j], expected, atol=1e-6)


def _horizontal_slide(positions, j):
    d = np.diff(positions[:, j, [0, 2]], axis=0)
    return np.linalg.norm(d, axis=-1).mean()


def _run(ik, roots, contacts, rot):
    raw, fixed = [], []
    for root, c in zip(roots, contacts, strict=True):
        f = _frame(root, rot, c)
        out = ik.apply(f)
        assert np.all(np.isfinite(out.positions)) and np.all(np.isfinite(out.rotations))
        raw.append(f.positions)
        fixed.append(out.positions)
    return np.array(raw), np.array(fixed)


def test_ik_reduces_foot_sliding_on_a_jittery_sequence():
    # The network's planted feet wobble by about a centimetre a frame (as its pelvis does), then
    # the left foot lifts: the IK must cut the slide while planted and let go after.
    rng = np.random.default_rng(1)
    rot = _standing(0.35)
    roots = np.array([0.0, 0.87, 0.0]) + rng.normal(scale=[0.01, 0.002, 0.01], size=(30, 3))
    contacts = [[1.0, 1.0]] * 20 + [[0.0, 1.0]] * 10
    raw, fixed = _run(FootContactIK(SK, blend=0.1, max_correction=0.05), roots, contacts, rot)
    for side in ("L", "R"):
        j = SK.index(f"Foot_{side}")
        before, after = _horizontal_slide(raw[:20], j), _horizontal_slide(fixed[:20], j)
        assert after < 0.35 * before, (side, before, after)
    # after release the left foot eases back onto the prediction, the gap halving each frame
    gaps = np.linalg.norm(fixed[20:, LEG_L.foot] - raw[20:, LEG_L.foot], axis=-1)
    assert gaps[-1] < 1e-3 and np.all(np.diff(gaps) <= 1e-9)


def test_ik_reduces_a_steady_drift_over_a_step():
    rot = _standing(0.35)
    roots = np.array([[0.01 * t, 0.87, 0.004 * t] for t in range(12)])
    raw, fixed = _run(FootContactIK(SK, blend=0.1, max_correction=0.2), roots, [[1.0, 1.0]] * 12, rot)
    j = LEG_L.foot
    before, after = _horizontal_slide(raw, j), _horizontal_slide(fixed, j)
    assert after < 0.5 * before, (before, after)


def test_ik_correction_is_bounded_and_gated_by_confidence():
    """The ankle never leaves the network's prediction by more than max_correction, and a
    contact below `confidence` is not locked at all."""
    rot = _standing(0.35)
    roots = np.array([[0.02 * t, 0.87, 0.0] for t in range(20)])  # 40 cm of drift while "planted"
    raw, fixed = _run(FootContactIK(SK, blend=0.1, max_correction=0.03), roots, [[1.0, 1.0]] * 20, rot)
    for leg in (LEG_L, LEG_R):
        gap = np.linalg.norm(fixed[:, leg.foot] - raw[:, leg.foot], axis=-1)
        assert gap.max() <= 0.03 + 1e-6 and gap.max() > 0.02, gap.max()
    raw, fixed = _run(FootContactIK(SK, confidence=0.8), roots, [[0.7, 0.9]] * 20, rot)
    np.testing.assert_allclose(fixed[:, LEG_L.foot], raw[:, LEG_L.foot], atol=1e-9)  # 0.7 < 0.8: free
    assert np.linalg.norm(fixed[:, LEG_R.foot] - raw[:, LEG_R.foot], axis=-1).max() > 0.01  # locked
    with pytest.raises(ValueError, match="max_correction"):
        FootContactIK(SK, max_correction=float("nan"))


def test_reset_forgets_the_lock():
    ik = FootContactIK(SK, blend=0.0)
    rot = _standing(0.3)
    ik.apply(_frame(np.array([0.0, 0.88, 0.0]), rot, [1.0, 1.0]))
    ik.reset()
    f = _frame(np.array([0.2, 0.88, 0.0]), rot, [1.0, 1.0])
    np.testing.assert_allclose(ik.apply(f).positions, f.positions, atol=1e-12)


@pytest.mark.dataset
def test_ik_reduces_sliding_on_a_noisy_mocap_walk(shared_clips):
    """Real mocap with the network's kind of error (a wobbling pelvis, noisy leg rotations), the
    ground-truth contacts: the IK lowers foot sliding and leaves the pose error about the same."""
    from model.bvh import read_bvh
    from model.metrics import compute_metrics

    clip = next(c for c in shared_clips if "walk_normal" in c.name)
    motion = read_bvh(clip, fps=20).slice(0, 100)
    g_pos, _ = motion.fk()
    F = motion.n_frames
    feet = g_pos[:, [LEG_L.foot, SK.index("Foot_R")]]  # (F, 2, 3)
    speed = np.linalg.norm(np.gradient(feet, axis=0), axis=-1) * 20
    contacts = ((speed < 0.4) & (feet[..., 1] < feet[..., 1].min(0) + 0.05)).astype(float)  # (F, 2)
    assert 0.2 < contacts.mean() < 0.9
    rng = np.random.default_rng(0)
    ik = FootContactIK(motion.skeleton)
    raw, fixed = [], []
    for t in range(F):
        rot = motion.l_rotations[t].copy()
        legs = [SK.index(n) for n in ("UpperLeg_L", "LowerLeg_L", "UpperLeg_R", "LowerLeg_R")]
        rot[legs] = quat_mul(rot[legs], quat_from_axis_angle(rng.normal(scale=0.03, size=(4, 3))))
        root = motion.l_translations[t, 1] + rng.normal(scale=0.012, size=3)
        l_trans = motion.l_translations[t].copy()
        l_trans[1] = root
        pos, _ = forward_kinematics(SK.parents, l_trans, rot)
        f = PoseFrame(root_position=root, rotations=rot, offsets=motion.l_translations[t].copy(),
                      contacts=contacts[t] * 0.9 + 0.05, positions=pos)
        raw.append(f)
        fixed.append(ik.apply(f))
    gt = {"positions": g_pos, "rotations": motion.l_rotations, "contacts": contacts}

    def as_dict(frames):
        return {"positions": np.stack([f.positions for f in frames]),
                "rotations": np.stack([f.rotations for f in frames]),
                "contacts": np.stack([f.contacts for f in frames])}

    m_raw, m_ik = compute_metrics(as_dict(raw), gt), compute_metrics(as_dict(fixed), gt)
    assert m_ik["foot_slide_cm"] < 0.6 * m_raw["foot_slide_cm"], (m_raw["foot_slide_cm"], m_ik["foot_slide_cm"])
    assert m_ik["joint_pos_cm"] < m_raw["joint_pos_cm"] + 1.0


def _reference_two_bone_ik(a, b, c, hip_rot, knee_rot, t, pole, eps=1e-6):
    """The solver's three steps in whole-array numpy on `model.rotations`: the reference."""
    def unit(v):
        n = np.linalg.norm(v)
        return (v / n if n > 1e-9 else np.zeros(3)), n

    def angle(u, v):
        return np.arccos(np.clip(u @ v, -1.0, 1.0))

    def about(axis, phi):
        return quat_from_axis_angle(axis * phi) if abs(phi) > 0 else np.array([0.0, 0.0, 0.0, 1.0])

    (ab, l_ab), (bc, l_bc), (ac, l_ac) = unit(b - a), unit(c - b), unit(c - a)
    at, l_at = unit(t - a)
    if l_at < 1e-9:
        at = ac if l_ac > 1e-9 else ab
    l_at = np.clip(l_at, abs(l_ab - l_bc) + eps, l_ab + l_bc - eps)
    axis, n = unit(np.cross(c - a, b - a))
    if n < 1e-6 * l_ab * l_bc:
        if pole is not None:
            axis, n = unit(np.cross(c - a, pole - a))
        if n < 1e-9:
            trial = np.array([1.0, 0, 0]) if abs(ac[0]) < 0.9 else np.array([0.0, 1, 0])
            axis = unit(np.cross(ac if l_ac > 1e-9 else ab, trial))[0]
    hip_now = angle(ac, ab) if l_ac > 1e-9 else 0.0
    hip_new = np.arccos(np.clip((l_ab**2 + l_at**2 - l_bc**2) / (2 * l_ab * l_at), -1, 1))
    knee_new = np.arccos(np.clip((l_ab**2 + l_bc**2 - l_at**2) / (2 * l_ab * l_bc), -1, 1))
    r_hip, r_knee = about(axis, hip_new - hip_now), about(axis, knee_new - angle(-ab, bc))
    hip_rot, knee_rot = quat_mul(r_hip, hip_rot), quat_mul(r_knee, quat_mul(r_hip, knee_rot))
    knee = a + quat_apply(r_hip, b - a)
    foot = knee + quat_apply(quat_mul(r_knee, r_hip), c - b)
    r_swing = quat_between(foot - a, at)
    hip_rot, knee_rot = quat_mul(r_swing, hip_rot), quat_mul(r_swing, knee_rot)
    knee = a + quat_apply(r_swing, knee - a)
    if pole is not None:
        k_dir, k_n = unit((knee - a) - ((knee - a) @ at) * at)
        p_dir, p_n = unit((pole - a) - ((pole - a) @ at) * at)
        if k_n > 1e-6 and p_n > 1e-6:
            r_twist = about(at, np.arctan2(np.cross(k_dir, p_dir) @ at, k_dir @ p_dir))
            hip_rot, knee_rot = quat_mul(r_twist, hip_rot), quat_mul(r_twist, knee_rot)
    return quat_normalize(hip_rot), quat_normalize(knee_rot)


def _same_rotation(got, want):
    return min(np.abs(got - want).max(), np.abs(got + want).max())


def test_two_bone_ik_agrees_with_the_numpy_reference():
    rng = np.random.default_rng(7)
    straight = bandai_tpose_rotations().copy()
    for k in range(60):
        rot = straight if k % 10 == 0 else _standing(rng.uniform(0.0, 0.8))
        g_pos, g_rot = _leg(rot)
        a, b, c = g_pos[LEG_L.upper], g_pos[LEG_L.lower], g_pos[LEG_L.foot]
        target = c + rng.normal(size=3) * (0.05 if k % 3 else 1.0)  # near, and often out of reach
        if k % 15 == 7:
            target = a.copy()  # on the hip
        pole = None if k % 4 == 0 else b + rng.normal(size=3) * 0.3
        args = (a, b, c, g_rot[LEG_L.upper], g_rot[LEG_L.lower], target, pole)
        for got, want in zip(two_bone_ik(*args), _reference_two_bone_ik(*args), strict=True):
            assert _same_rotation(got, want) < 1e-9, (k, got, want)


@pytest.mark.parametrize("settings", [{}, {"blend": 0.1, "max_correction": 0.05}, {"blend": 0.0, "release": 1.0},
                                      {"confidence": 0.8, "max_correction": 0.2}])
def test_solved_frames_are_their_own_forward_kinematics_and_keep_everything_else(settings):
    """Each output frame against the numpy core: positions are the FK of its rotations (1e-9),
    only the leg joints' rotations change, a foot keeps its global rotation, and a locked foot
    is where ``targets`` put it when it is in reach."""
    rng = np.random.default_rng(2)
    ik = FootContactIK(SK, **settings)
    rot = _standing(0.35)
    legs = {j for leg in (LEG_L, LEG_R) for j in (leg.upper, leg.lower, leg.foot)}
    solved = 0
    for t in range(40):
        if t == 25:
            ik.reset()
        root = np.array([0.01 * t, 0.87, 0.004 * t]) + rng.normal(scale=0.01, size=3)
        contacts = rng.choice([0.0, 0.6, 0.9, 1.0], size=2) if t % 9 else np.zeros(2)
        f = _frame(root, rot if t % 13 else bandai_tpose_rotations().copy(), contacts)
        feet = f.positions[[LEG_L.foot, LEG_R.foot]]
        targets, active = ik.targets(feet, contacts)
        got = ik.apply(f)
        pos, g_rot = _fk(root, got.rotations)
        np.testing.assert_allclose(got.positions, pos, rtol=0, atol=1e-9)
        _, g_rot_in = _fk(root, f.rotations)
        others = [j for j in range(SK.n_joints) if j not in legs]
        np.testing.assert_array_equal(got.rotations[others], f.rotations[others])
        for side, leg, target, on in zip("LR", (LEG_L, LEG_R), targets, active, strict=True):
            assert _same_rotation(g_rot[leg.foot], g_rot_in[leg.foot]) < 1e-9
            if on and np.linalg.norm(target - got.positions[leg.upper]) < leg_reach(SK, side=side) - 1e-3:
                solved += 1
                np.testing.assert_allclose(got.positions[leg.foot], target, rtol=0, atol=1e-9)
    assert solved > 0
