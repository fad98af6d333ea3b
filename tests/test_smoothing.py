"""model.smoothing: the One Euro pose filter quiets noise on a still pose, follows motion, stays FK-consistent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.kinematics import forward_kinematics
from model.pose import PoseFrame, local_translations
from model.rotations import quat_angle, quat_from_axis_angle, quat_mul, quat_slerp
from model.skeleton import bandai_skeleton
from model.smoothing import PoseSmoother, SmoothingConfig

SK = bandai_skeleton()
J = SK.n_joints


def _frame(rotations: np.ndarray, root: np.ndarray) -> PoseFrame:
    l_trans = SK.offsets.copy()
    l_trans[0] = root - SK.offsets[1]
    positions, _ = forward_kinematics(SK.parents, l_trans, rotations)
    return PoseFrame(root_position=root, rotations=rotations, offsets=SK.offsets.copy(),
                     contacts=np.array([1.0, 0.0]), positions=positions)


def _noisy(rng, base_rot, base_root, deg: float, cm: float) -> PoseFrame:
    turn = quat_from_axis_angle(rng.normal(size=(J, 3)) * np.radians(deg))
    turn[0] = [0, 0, 0, 1]
    return _frame(quat_mul(base_rot, turn), base_root + rng.normal(size=3) * cm / 100)


def test_noise_on_a_still_pose_is_reduced_and_positions_stay_fk():
    rng = np.random.default_rng(0)
    base = np.tile([0.0, 0.0, 0.0, 1.0], (J, 1))
    root = np.array([0.0, 0.95, 2.0])
    sm = PoseSmoother(SK)
    raw_err, out_err = [], []
    for k in range(60):
        frame = _noisy(rng, base, root, deg=4.0, cm=1.0)
        out = sm.apply(frame)
        if k >= 20:
            raw_err.append(quat_angle(frame.rotations, base).mean())
            out_err.append(quat_angle(out.rotations, base).mean())
        ref = _frame(out.rotations, out.root_position)
        np.testing.assert_allclose(out.positions, ref.positions, atol=1e-9)
        assert out.contacts is frame.contacts or np.array_equal(out.contacts, frame.contacts)
    assert np.mean(out_err) < 0.7 * np.mean(raw_err)  # a pass-through gives 1.0


def test_motion_is_followed_and_the_input_is_not_modified():
    sm = PoseSmoother(SK)
    still = np.tile([0.0, 0.0, 0.0, 1.0], (J, 1))
    assert sm.apply(_frame(still, np.zeros(3))).rotations is not None  # first frame passes
    bent = still.copy()
    bent[SK.index("UpperLeg_L")] = quat_from_axis_angle(np.array([1.2, 0.0, 0.0]))
    target = _frame(bent, np.array([0.5, 0.9, 0.0]))
    keep = target.rotations.copy()
    for _ in range(15):  # 0.75 s at 20 Hz
        out = sm.apply(target)
    np.testing.assert_array_equal(target.rotations, keep)
    assert quat_angle(out.rotations, bent).max() < np.radians(2.0)
    assert np.linalg.norm(out.root_position - target.root_position) < 0.01
    sm.reset()
    first = sm.apply(_frame(still, np.zeros(3)))
    np.testing.assert_allclose(first.rotations, still)


def test_bad_settings_and_frames_are_named():
    with pytest.raises(ValueError, match="min_cutoff"):
        SmoothingConfig(min_cutoff=0)
    with pytest.raises(ValueError, match="beta"):
        SmoothingConfig(beta=float("nan"))
    with pytest.raises(ValueError, match="offsets_alpha"):
        SmoothingConfig(offsets_alpha=0)
    sm = PoseSmoother(SK)
    bad = _frame(np.tile([0.0, 0.0, 0.0, 1.0], (J, 1)), np.zeros(3))
    bad.root_position = np.array([np.nan, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        sm.apply(bad)


def _reference_apply(sm: PoseSmoother, state: dict, frame: PoseFrame) -> PoseFrame:
    """One step of the filter in whole-array numpy on the core (`quat_angle`, `quat_slerp`,
    `local_translations`, `forward_kinematics`): the reference the smoother is held to."""
    c, dt = sm.config, sm.dt
    rot, root, offsets = (np.asarray(a, dtype=np.float64) for a in (frame.rotations, frame.root_position,
                                                                      frame.offsets))
    if not state:
        state.update(rot=rot.copy(), root=root.copy(), offsets=offsets.copy(), speed=np.zeros(len(rot)),
                     root_speed=0.0)
        return frame
    alpha = lambda cutoff: 1.0 / (1.0 + 1.0 / (2.0 * np.pi * cutoff) / dt)
    a_d = alpha(c.d_cutoff)
    state["speed"] = state["speed"] + a_d * (quat_angle(state["rot"], rot) / dt - state["speed"])
    state["rot"] = quat_slerp(state["rot"], rot, alpha(c.min_cutoff + c.beta * state["speed"]))
    root_speed = float(np.linalg.norm(root - state["root"])) / dt
    state["root_speed"] += a_d * (root_speed - state["root_speed"])
    a_root = alpha(c.root_min_cutoff + c.root_beta * state["root_speed"])
    state["root"] = state["root"] + a_root * (root - state["root"])
    state["offsets"] = state["offsets"] + c.offsets_alpha * (offsets - state["offsets"])
    l_trans = local_translations(state["root"], state["rot"], state["offsets"], root="floor")
    positions, _ = forward_kinematics(SK.parents, l_trans, state["rot"])
    return dataclasses.replace(frame, rotations=state["rot"], root_position=state["root"], offsets=state["offsets"],
                               positions=positions)


def test_the_filter_agrees_with_the_numpy_reference():
    rng = np.random.default_rng(5)
    base = quat_from_axis_angle(rng.normal(size=(J, 3)))
    base[0] = [0, 0, 0, 1]
    sm, state = PoseSmoother(SK), {}
    root = np.array([0.0, 0.9, 2.0])
    for k in range(40):
        frame = _noisy(rng, base, root + [0.03 * k, 0, 0], deg=20.0 if k % 7 else 0.0, cm=2.0)
        if k == 20:
            frame.rotations[3] *= -1  # the same rotation from the other hemisphere: the shorter arc
            frame.offsets = frame.offsets * 1.1
        got, want = sm.apply(frame), _reference_apply(sm, state, frame)
        for name in ("rotations", "root_position", "offsets", "positions", "contacts"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=0, atol=1e-9, err_msg=name)
