"""sim.session / sim.live / sim.variations / sim.bench: session arrays, ground truth, counts, streaming."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.bvh import read_bvh
from model.kinematics import forward_kinematics
from model.sensor import SensorSpec
from sim import dataset_variations
from sim.assets import DEMO_CLIPS, demo_clip_path
from sim.body import BodyShape
from sim.live import VirtualLidar
from sim.session import Rig, load_session, save_session, simulate_session

KEYS = {
    "points", "frame_offsets", "foreground", "beam_index", "timestamps", "T_world_sensor", "joint_names",
    "gt_joint_positions", "gt_contacts", "empty_frames", "sensor", "gt_root_positions", "gt_rotations",
    "gt_offsets", "floor_y", "body", "room", "mount", "lidar", "seed", "sensor_profile",
}


@pytest.fixture(scope="module")
def walk_session():
    return simulate_session(demo_clip_path("walk"), seed=7, empty_frames=6, body="original")


def test_session_keys_shapes_and_types(walk_session):
    s = walk_session
    assert set(s) == KEYS
    F, J = 6 + 130, 22
    P = s["frame_offsets"][-1]
    assert s["points"].shape == (P, 3) and s["points"].dtype == np.float32
    assert s["frame_offsets"].shape == (F + 1,) and s["frame_offsets"].dtype == np.int64
    assert s["frame_offsets"][0] == 0 and np.all(np.diff(s["frame_offsets"]) > 0)
    assert s["foreground"].shape == (P,) and s["foreground"].dtype == bool
    assert s["beam_index"].shape == (P,) and s["beam_index"].dtype == np.int32
    np.testing.assert_allclose(s["timestamps"], np.arange(F) / 20.0)
    assert s["T_world_sensor"].shape == (4, 4)
    assert list(s["joint_names"])[:2] == ["joint_Root", "Hips"] and len(s["joint_names"]) == J
    assert s["gt_joint_positions"].shape == (F, J, 3)
    assert s["gt_contacts"].shape == (F, 2) and s["gt_contacts"].dtype == bool
    assert int(s["empty_frames"]) == 6
    assert SensorSpec.from_json(str(s["sensor"])) == SensorSpec()
    assert s["gt_root_positions"].shape == (F, 3) and s["gt_rotations"].shape == (F, J, 4)
    assert s["gt_offsets"].shape == (J, 3) and float(s["floor_y"]) == 0.0
    assert BodyShape.from_json(str(s["body"])) == BodyShape()
    for key in ("room", "mount", "lidar"):
        json.loads(str(s[key]))


def test_empty_frames_are_the_empty_room(walk_session):
    s = walk_session
    E = int(s["empty_frames"])
    fg_end = s["frame_offsets"][E]
    assert not s["foreground"][:fg_end].any()
    assert np.isnan(s["gt_joint_positions"][:E]).all() and np.isnan(s["gt_root_positions"][:E]).all()
    assert np.isnan(s["gt_rotations"][:E]).all() and not s["gt_contacts"][:E].any()
    assert np.isfinite(s["gt_joint_positions"][E:]).all()
    fg = np.add.reduceat(s["foreground"].astype(int), s["frame_offsets"][:-1])
    assert np.all(fg[E:] > 50)  # the performer is in view in every clip frame


def test_original_body_ground_truth_is_the_clips_fk(walk_session):
    """--body original: gt_joint_positions == FK of the clip resampled to 20 Hz, clip coordinates."""
    s = walk_session
    E = int(s["empty_frames"])
    fk = read_bvh(demo_clip_path("walk"), fps=20).global_positions()
    np.testing.assert_allclose(s["gt_joint_positions"][E:], fk, atol=1e-3)


def test_ground_truth_rebuilds_from_root_rotations_offsets():
    """FK of (gt_root_positions on Hips, gt_rotations, gt_offsets) gives gt_joint_positions."""
    s = simulate_session(demo_clip_path("wave"), seed=3, body="random", empty_frames=2, room="floor")
    E = int(s["empty_frames"])
    l_trans = np.broadcast_to(s["gt_offsets"], s["gt_rotations"][E:].shape[:-1] + (3,)).copy()
    l_trans[:, 0] = 0.0
    l_trans[:, 1] = s["gt_root_positions"][E:]
    from model.skeleton import bandai_skeleton

    g, _ = forward_kinematics(bandai_skeleton().parents, l_trans, s["gt_rotations"][E:])
    np.testing.assert_allclose(g, s["gt_joint_positions"][E:], atol=1e-9)
    # the body was not the clip's: its bones differ
    assert not np.allclose(s["gt_offsets"], read_bvh(demo_clip_path("wave")).skeleton.offsets)


def test_session_points_match_their_flags_and_world(walk_session):
    """Foreground points, taken to the world with T_world_sensor, sit around the true skeleton."""
    s = walk_session
    T = s["T_world_sensor"]
    E = int(s["empty_frames"])
    for k in (E, E + 60, E + 129):
        a, b = s["frame_offsets"][k], s["frame_offsets"][k + 1]
        pts = s["points"][a:b][s["foreground"][a:b]].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        joints = s["gt_joint_positions"][k]
        d = np.linalg.norm(pts[:, None] - joints[None, 1:], axis=-1).min(axis=1)
        assert np.all(d < 0.3)  # every performer return is within 30 cm of some joint
        assert pts[:, 1].min() > -0.05 and pts[:, 1].max() < 1.8


def test_same_seed_same_session_other_seed_other():
    a = simulate_session(demo_clip_path("wave"), seed=11, body="random")
    b = simulate_session(demo_clip_path("wave"), seed=11, body="random")
    c = simulate_session(demo_clip_path("wave"), seed=12, body="random")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert str(a["body"]) != str(c["body"]) and not np.array_equal(a["T_world_sensor"], c["T_world_sensor"])


def _median_foreground(distance, heading):
    rig = Rig(demo_clip_path("wave"), seed=0, distance=distance, heading_deg=heading, room="floor",
              dropout=0.0, noise_std=0.0)
    return float(np.median([rig.sensor.true_ranges(rig.pose(k))[1].sum() for k in range(0, rig.n_clip_frames, 4)]))


def test_point_counts_at_2_3_5_m():
    """The performer facing the sensor (1 m high): returns on the body a frame at 2, 3 and 5 m.

    Measured: about 730 / 375 / 140 (front) and 450 / 255 / 93 (side on). The paper reports
    200-300 after background filtering; the 0.625° beam grid alone gives more at 3 m (see
    docs/simulator.md; `body_dropout` models the difference).
    """
    front = {d: _median_foreground(d, 180.0) for d in (2.0, 3.0, 5.0)}
    side = {d: _median_foreground(d, 90.0) for d in (2.0, 3.0, 5.0)}
    print("foreground points per frame, front:", front, "side:", side)
    assert 600 < front[2.0] < 900 and 300 < front[3.0] < 450 and 110 < front[5.0] < 180
    assert 200 < side[3.0] < 320
    # farther is fewer, roughly as 1 / distance² once the whole body is in view
    assert front[3.0] / front[5.0] == pytest.approx((5 / 3) ** 2, rel=0.2)


def test_body_dropout_thins_only_the_performer():
    rig = Rig(demo_clip_path("wave"), seed=0, distance=3.0, heading_deg=180.0, room="random",
              dropout=0.0, body_dropout=0.3)
    fg = [rig.scan(k).foreground.sum() for k in range(0, rig.n_clip_frames, 8)]
    assert 230 < np.median(fg) < 300  # 0.7 x about 375: the paper's 200-300
    assert len(rig.scan_clip_frame(None, np.random.default_rng(0)).points) == np.isfinite(rig.sensor.room_range).sum()


def test_contacts_walk_alternates_and_standing_is_planted():
    walk = simulate_session(demo_clip_path("walk"), seed=1, room="none")["gt_contacts"]
    wave = simulate_session(demo_clip_path("wave"), seed=1, room="none")["gt_contacts"]
    assert wave.mean() > 0.9  # standing and waving: both feet down
    assert 0.3 < walk[:, 0].mean() < 0.7 and 0.3 < walk[:, 1].mean() < 0.7
    assert (walk[:, 0] != walk[:, 1]).mean() > 0.5  # mostly one foot at a time
    # the contact pattern changes every half stride or so: a 1 s cycle at 20 Hz
    changes = np.count_nonzero(np.diff(walk[:, 0].astype(int)))
    assert 6 <= changes <= 20


def test_long_walk_never_passes_through_the_sensor():
    for seed in range(6):
        rig = Rig(demo_clip_path("walk"), seed=seed, distance=2.0, room="none")
        sensor = np.asarray(rig.placement.mount.position)[[0, 2]]
        d = np.linalg.norm(rig.g_positions[:, 1][:, [0, 2]] - sensor, axis=1)
        assert d.min() >= 0.8
    rig = Rig(demo_clip_path("walk"), seed=0, distance=2.0, heading_deg=0.0, room="none")
    assert rig.placement.distance > 2.0  # walking straight at the sensor: it backs off


def test_bad_session_input():
    clip = demo_clip_path("wave")
    with pytest.raises(ValueError, match="distance must be in"):
        simulate_session(clip, distance=-1)
    with pytest.raises(ValueError, match="sensor_height must be a number"):
        simulate_session(clip, sensor_height="high")
    with pytest.raises(ValueError, match="body must be 'original', 'random', 'mesh', .* got 'fat'"):
        simulate_session(clip, body="fat")
    with pytest.raises(ValueError, match="room must be"):
        simulate_session(clip, room="castle")
    with pytest.raises(ValueError, match="empty_frames must be a non-negative integer, got -3"):
        simulate_session(clip, empty_frames=-3)
    with pytest.raises(FileNotFoundError, match="no BVH clip at"):
        simulate_session("/nonexistent/clip.bvh")
    from model.bvh import Motion
    from model.skeleton import Skeleton

    tiny = Motion(Skeleton(("a", "b"), np.array([-1, 0]), np.zeros((2, 3))), np.tile([0, 0, 0, 1.0], (3, 2, 1)),
                  np.zeros((3, 2, 3)), 0.05)
    with pytest.raises(ValueError, match="needs the 22-joint Bandai Namco skeleton"):
        simulate_session(tiny)


def test_save_and_load_round_trip(tmp_path, walk_session):
    path = tmp_path / "s.npz"
    save_session(path, walk_session)
    back = load_session(path)
    assert set(back) == KEYS
    for k in KEYS:
        np.testing.assert_array_equal(back[k], walk_session[k])


def test_live_stream_timing_loop_and_truth():
    live = VirtualLidar(demo_clip_path("wave"), seed=5, loop=True, empty_frames=3)
    F = live.rig.n_clip_frames
    frames = []
    for i, f in enumerate(live.scans()):
        frames.append(f)
        if i == 3 + F + 2:
            break
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(len(frames)) / 20.0)
    assert [f.clip_frame for f in frames[:4]] == [None, None, None, 0]
    assert frames[3 + F].clip_frame == 0  # looped
    assert not any(f.foreground.any() for f in frames[:3]) and frames[3].foreground.sum() > 50
    t, pts = next(live.frames())
    assert t == 0.0 and pts.dtype == np.float32 and pts.shape[1] == 3
    once = VirtualLidar(demo_clip_path("wave"), seed=5, loop=False)
    assert sum(1 for _ in once.frames()) == F == once.n_frames
    assert live.T_world_sensor.shape == (4, 4) and live.floor_y == 0.0


def test_live_default_is_the_bundled_demo_clip():
    assert demo_clip_path().name == DEMO_CLIPS["walk"] and demo_clip_path().is_file()
    for name in DEMO_CLIPS:
        m = read_bvh(demo_clip_path(name))
        assert m.n_frames * m.frame_time <= 30.0 + 1e-6
    with pytest.raises(KeyError, match="no bundled clip 'jump'"):
        demo_clip_path("jump")
    live = VirtualLidar()
    assert live.rig.n_clip_frames == 130


def test_dataset_variations_feed_simulate_session():
    rng = np.random.default_rng(0)
    draws = [dataset_variations(rng) for _ in range(3)]
    assert len({d["seed"] for d in draws}) == 3
    assert all(isinstance(d["body"], BodyShape) and 2.0 <= d["distance"] <= 5.0 for d in draws)
    s = simulate_session(demo_clip_path("wave"), **draws[0])
    assert abs(s["T_world_sensor"][1, 3] - draws[0]["sensor_height"]) < 1e-9


def test_bench_frame_reports_timings():
    from sim.bench import bench_frame

    r = bench_frame(n=20, warmup=2)
    assert {"median_ms", "p99_ms", "mean_ms", "points_per_frame", "foreground_per_frame"} <= set(r)
    assert 0 < r["median_ms"] < 50 and r["foreground_per_frame"] > 100


@pytest.mark.dataset
def test_original_body_on_shared_clips_equals_their_fk(shared_clips):
    """On clips of the shared dataset (a walk, a run, a kick): ground truth == FK at 20 Hz."""
    wanted = ("walk_normal_002", "run_happy_001", "kick_normal_001")
    picked = [p for p in shared_clips if any(w in p.name for w in wanted)]
    assert len(picked) == 3, [p.name for p in picked]
    for path in picked:
        s = simulate_session(path, seed=0, body="original", empty_frames=2, room="floor")
        fk = read_bvh(path, fps=20).global_positions()
        # joint_Root is pinned to the origin (its motion, if any, is folded into Hips)
        np.testing.assert_allclose(s["gt_joint_positions"][2:, 1:], fk[:, 1:], atol=1e-3, err_msg=path.name)
