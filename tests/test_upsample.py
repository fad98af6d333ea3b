"""tracker.upsample: the 60 Hz grid, the forecast's causality, the blend's continuity, and the
commands that write 60 Hz."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.pose import PoseFrame
from model.rotations import (
    quat_from_axis_angle,
    quat_mul,
    quat_normalize,
)
from model.skeleton import bandai_skeleton
from tracker.upsample import (
    METHODS,
    WEIGHTS,
    ConstantVelocity,
    LearnedForecaster,
    Upsampler,
    display_rate_poses,
    make_upsampler,
    upsample_poses,
)

SK = bandai_skeleton()
J = SK.n_joints
ASSETS = Path(__file__).resolve().parents[1] / "sim" / "assets"


def _pose(root, rotations) -> PoseFrame:
    from model.kinematics import forward_kinematics
    from model.pose import local_translations

    root = np.asarray(root, dtype=np.float64)
    rot = quat_normalize(np.asarray(rotations, dtype=np.float64))
    l_trans = local_translations(root, rot, SK.offsets, root="origin")
    positions = forward_kinematics(SK.parents, l_trans, rot)[0]
    return PoseFrame(root, rot, SK.offsets.copy(), np.array([1.0, 0.0]), positions)


def _motion(n: int, *, seed: int = 0, rate: float = 20.0, t0: float = 3.0) -> list[tuple[float, PoseFrame]]:
    """A smooth random motion: every joint turning about its own axis, the root walking."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(J, 3))
    phase = rng.uniform(0, 6, J)
    out = []
    for k in range(n):
        t = t0 + k / rate
        aa = axes * (0.3 * np.sin(2.0 * t + phase))[:, None]
        aa[0] = 0.0
        out.append((t, _pose([0.4 * t, 0.9 + 0.02 * np.sin(5 * t), 1.0], quat_from_axis_angle(aa))))
    return out


# --- the grid ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_the_forecast_never_reads_a_later_frame(method):
    """Every step before a frame's time is the same whatever that frame and the later ones hold."""
    frames = _motion(30)
    changed = frames[:17] + [(t, _pose(p.root_position + 0.5, np.roll(p.rotations, 1, axis=0)))
                             for t, p in frames[17:]]
    a = upsample_poses(make_upsampler(method), frames)
    b = upsample_poses(make_upsampler(method), changed)
    cut = frames[17][0] - 0.25 / 60
    before_a = [s for s in a if s.step / 60 + frames[0][0] < cut]
    before_b = [s for s in b if s.step / 60 + frames[0][0] < cut]
    assert len(before_a) == len(before_b) == 17 * 3
    for sa, sb in zip(before_a, before_b, strict=True):
        assert sa.step == sb.step and sa.time == sb.time
        np.testing.assert_array_equal(sa.pose.rotations, sb.pose.rotations)
        np.testing.assert_array_equal(sa.pose.root_position, sb.pose.root_position)
    after = [(sa, sb) for sa, sb in zip(a, b, strict=True) if sa.step >= 17 * 3]
    assert any(not np.allclose(sa.pose.positions, sb.pose.positions) for sa, sb in after)  # the change shows


def test_step_times_are_even_and_increasing_through_a_dropped_frame():
    frames = _motion(20)
    dropped = [(t, None if k == 9 else p) for k, (t, p) in enumerate(frames)]
    steps = upsample_poses(make_upsampler("constant-velocity"), dropped)
    times = np.array([s.time for s in steps])
    assert [s.step for s in steps] == list(range(len(steps)))
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-9)
    assert times[0] == frames[0][0] and len(steps) == 19 * 3 + 3  # through frame 19, then the tail
    from_8 = [s for s in steps if s.source_time == frames[8][0]]
    assert len(from_8) == 6 and all(s.predicted for s in from_8[1:])  # six steps across the gap


def test_past_the_horizon_nothing_then_the_grid_goes_on():
    frames = _motion(12)
    gap = [(t, None if 4 <= k <= 8 else p) for k, (t, p) in enumerate(frames)]
    up = make_upsampler("constant-velocity")
    steps = upsample_poses(up, gap)
    from_3 = [s for s in steps if s.source_time == frames[3][0]]
    assert max(s.horizon_s for s in from_3) <= up.max_horizon_s + 1e-9
    resumed = next(s for s in steps if s.source_time == frames[9][0])
    assert resumed.step == 27 and resumed.time == pytest.approx(frames[9][0], abs=1e-9)
    assert resumed.blend == 0.0 and not resumed.predicted  # a fresh start: nothing to blend from


def test_constant_velocity_is_exact_on_constant_velocity_motion():
    rate_aa = np.random.default_rng(3).normal(size=(J, 3)) * 0.4
    rate_aa[0] = 0.0
    base = quat_normalize(np.random.default_rng(4).normal(size=(J, 4)))
    base[0] = [0, 0, 0, 1]

    def at(t):  # local rotations turning at a constant rate, root at constant velocity
        return _pose([0.3 * t, 0.9, -0.2 * t], quat_mul(base, quat_from_axis_angle(rate_aa * t)))

    frames = [(k / 20, at(k / 20)) for k in range(8)]
    # the first frame has no velocity yet (its steps hold it); a fast settle forgets that at once
    steps = upsample_poses(make_upsampler("constant-velocity", settle=20.0), frames)
    checked = [s for s in steps if s.source_time >= frames[2][0]]
    assert len(checked) == 6 * 3  # frames 2..7, the last one with its two tail steps
    for s in checked:
        np.testing.assert_allclose(s.pose.positions, at(s.time).positions, atol=1e-7)


def test_a_correction_continues_what_was_shown():
    """No snap: right after a frame corrects the forecast, the blended stream passes through the
    last shown step with the velocity it had (position and velocity continuous)."""
    frames = _motion(10)
    up = make_upsampler("constant-velocity")
    shown = []
    for t, p in frames[:6]:
        shown += list(up.steps_before(t))
        up.push(t, p)
        shown.append(up.next())
    shown += list(up.steps_before(frames[6][0]))
    jolt = frames[6][1].copy(root_position=frames[6][1].root_position + [0.05, 0, 0])
    up.push(frames[6][0], jolt)
    m1 = shown[-1]
    root1, rot1, _ = up._shown(m1.step)
    np.testing.assert_allclose(root1, m1.pose.root_position, atol=1e-12)  # through the last shown step
    np.testing.assert_allclose(np.abs(np.sum(rot1 * m1.pose.rotations, axis=-1)), 1.0, atol=1e-9)
    # the offset's share leaves it flat and its per-step change at slope 1: the velocity carries on
    h = 1e-6
    w_e, w_v = up._weights(m1.step + h)
    assert abs(w_e - 1.0) < 1e-9 and w_v == pytest.approx(h, rel=1e-4)
    corrected = up.next()
    assert corrected.corrected and 0 < corrected.blend < 1
    assert corrected.predicted


def test_bad_settings_and_times_are_refused_or_restart():
    with pytest.raises(ValueError, match="rate_hz must be within 1..1000"):
        Upsampler(ConstantVelocity(), SK.parents, rate_hz=0)
    with pytest.raises(ValueError, match="settle must be within"):
        Upsampler(ConstantVelocity(), SK.parents, settle=float("nan"))
    with pytest.raises(ValueError, match="max_horizon_s"):
        Upsampler(ConstantVelocity(), SK.parents, max_horizon_s=-1)
    with pytest.raises(ValueError, match="upsampler method must be one of"):
        make_upsampler("spline")
    up = make_upsampler("constant-velocity")
    t, p = _motion(1)[0]
    with pytest.raises(ValueError, match="time must be finite"):
        up.push(float("inf"), p)
    up.push(t, p)
    up.push(t - 5.0, p)  # the sensor's clock went back: a new grid
    assert up.anchor == t - 5.0 and up.next().step == 0


@pytest.mark.skipif(not WEIGHTS.is_file(), reason="the learned upsampler's weights are not committed")
def test_the_learned_forecaster_rebuilds_from_its_checkpoint_and_falls_back_on_uneven_frames():
    f = LearnedForecaster()
    assert f.cfg.n_in == f._layers[0][0].shape[0] and f.cfg.n_out == f._layers[-1][0].shape[1]
    import torch

    x = np.random.default_rng(0).normal(size=f.cfg.n_in).astype(np.float32)
    with torch.no_grad():
        reference = f.net(torch.from_numpy(x)[None])[0].numpy()
    np.testing.assert_allclose(f.forward(x), reference, atol=1e-5)
    from tracker.upsample import KeyPose

    uneven = _motion(4, rate=13.0)
    for t, p in uneven:
        f.observe(KeyPose.of(t, p))
    cv = ConstantVelocity()
    for t, p in uneven:
        cv.observe(KeyPose.of(t, p))
    for a, b in zip(f.tangent(1 / 60), cv.tangent(1 / 60), strict=True):
        np.testing.assert_array_equal(a, b)


def test_display_rate_poses_fill_the_grid_from_the_first_pose():
    frames = [(t, None) for t, _ in _motion(2, t0=1.0)] + _motion(6, t0=1.1)
    times, poses = display_rate_poses(frames, method="constant-velocity")
    assert times[0] == pytest.approx(1.1) and len(poses) == 6 * 3
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-9)
    assert all(p is not None for p in poses)


# --- the commands --------------------------------------------------------------------------------------


def test_infer_and_simulate_write_60hz_from_the_same_first_frame(tmp_path, capsys):
    from model.bvh import read_bvh, write_bvh
    from server.cli import main

    clip = tmp_path / "short.bvh"
    write_bvh(clip, read_bvh(ASSETS / "dataset-1_walk_normal_001.bvh", fps=20).slice(0, 30))
    session, gt60, gt20 = tmp_path / "s.npz", tmp_path / "gt60.bvh", tmp_path / "gt20.bvh"
    assert main(["simulate", str(clip), "-o", str(session), "--empty-frames", "10", "--seed", "2",
                 "--gt-bvh", str(gt60), "--gt-rate", "60"]) == 0
    assert main(["simulate", str(clip), "--seed", "2", "--gt-bvh", str(gt20)]) == 0
    g60, g20 = read_bvh(gt60), read_bvh(gt20)
    assert g60.frame_time == pytest.approx(1 / 60) and g60.n_frames == 3 * (g20.n_frames - 1) + 1
    p60, _ = g60.fk()
    p20, _ = g20.fk()
    np.testing.assert_allclose(p60[::3], p20, atol=1e-4)  # every third 60 Hz frame is a 20 Hz one (BVH decimals)
    assert main(["simulate", str(clip), "-o", str(tmp_path / "x.npz"), "--gt-rate", "60"]) != 0  # no --gt-bvh
    assert "--gt-rate 60: needs --gt-bvh" in capsys.readouterr().err

    out60, out20 = tmp_path / "m60.bvh", tmp_path / "m20.bvh"
    assert main(["infer", str(session), "-o", str(out20), "--json", str(tmp_path / "m.json")]) == 0
    assert main(["infer", str(session), "-o", str(out60), "--rate", "60"]) == 0
    m60, m20 = read_bvh(out60), read_bvh(out20)
    assert m60.frame_time == pytest.approx(1 / 60)
    # from the first pose: its first frame is the 20 Hz file's first frame, then three steps a frame
    assert m60.n_frames == 3 * (m20.n_frames - 1) + 3
    a, _ = m60.fk()
    b, _ = m20.fk()
    np.testing.assert_allclose(a[0], b[0], atol=1e-4)
    first = next(k for k, r in enumerate(json.loads((tmp_path / "m.json").read_text())) if r is not None)
    assert first == 0


def test_bench_times_every_upsampler(tmp_path):
    from server.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--frames", "10", "--rate", "0", "--upsample", "--json", str(out)]) == 0
    report = json.loads(out.read_text())["upsample_ms"]
    assert set(report) == set(METHODS)
    for r in report.values():
        assert 0 < r["frame"]["p50"] <= r["frame"]["p99"] and r["output_steps"] > 0
