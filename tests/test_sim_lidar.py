"""sim.lidar: sensor frame convention, exact beam directions, noise, foreground flags, fast = reference."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from model.sensor import SensorSpec
from sim.assets import demo_clip_path
from sim.lidar import LidarNoise, Mount, VirtualLidarSensor
from sim.room import Box, Room, floor_only
from sim.session import Rig

SPEC = SensorSpec()
CLEAN = LidarNoise(range_std=0.0, dropout=0.0)


def _hit_points(room: Room, mount: Mount, noise: LidarNoise = CLEAN, seed: int = 0) -> np.ndarray:
    scan = VirtualLidarSensor(SPEC, mount, room.mesh(), None, noise).scan(None, np.random.default_rng(seed))
    return scan.points


def test_mount_rotation_is_proper_and_level_by_default():
    for yaw, pitch, roll in [(0, 0, 0), (37, -12, 4), (-150, 20, -3)]:
        R = Mount((0, 1, 0), yaw, pitch, roll).rotation()
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    R = Mount((0, 1, 0), yaw_deg=0).rotation()
    np.testing.assert_allclose(R[:, 0], [0, 0, 1], atol=1e-12)  # forward: +z
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)  # left: +x (right-handed, y up)
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)  # up: +y
    np.testing.assert_allclose(Mount((0, 0, 0), yaw_deg=90).rotation()[:, 0], [1, 0, 0], atol=1e-12)


def test_sensor_frame_convention_x_forward_y_left_z_up():
    """A wall ahead lands on +x; a box on the sensor's left on +y; a box above on +z."""
    mount = Mount((0.0, 1.0, 0.0), yaw_deg=0.0)  # at 1 m, looking along world +z; its left is world +x
    ahead = Room((Box("wall", (0.0, 1.0, 4.05), (20.0, 10.0, 0.1)),))
    p = _hit_points(ahead, mount)
    np.testing.assert_allclose(p[:, 0], 4.0, atol=1e-4)  # x forward: the plane x = 4 in the sensor frame
    left = Room((Box("box", (2.0, 1.0, 3.0), (0.5, 0.5, 0.5)),))
    p = _hit_points(left, mount)
    assert len(p) > 20 and np.all(p[:, 1] > 1.5) and np.all(np.abs(p[:, 2]) < 0.3)
    above = Room((Box("box", (0.0, 1.8, 3.0), (0.5, 0.4, 0.5)),))
    p = _hit_points(above, mount)
    assert len(p) > 20 and np.all(p[:, 2] > 0.55) and np.all(np.abs(p[:, 1]) < 0.3)


def test_pitch_and_roll_signs():
    wall = Room((Box("wall", (0.0, 1.0, 4.05), (20.0, 20.0, 0.1)),))
    target = np.array([0.0, 1.0, 4.0])  # level with the sensor, straight ahead
    for pitch, roll in [(10.0, 0.0), (0.0, 10.0)]:
        mount = Mount((0.0, 1.0, 0.0), 0.0, pitch, roll)
        s = mount.rotation().T @ (target - np.asarray(mount.position))
        if pitch:
            assert s[2] < 0  # tilted up: a level point is below the centre
            assert np.degrees(np.arctan2(s[2], s[0])) == pytest.approx(-10.0)
        p = _hit_points(wall, mount)
        g = p @ mount.rotation().T + mount.position
        np.testing.assert_allclose(g[:, 2], 4.0, atol=1e-4)  # every return is on the wall, in the world too
    left_point = Mount((0, 1, 0), 0, 0, 10.0).rotation().T @ np.array([1.0, 0.0, 0.0])
    assert left_point[2] < 0  # rolled left-side up: a level point on the left appears below


def test_returns_lie_exactly_on_their_beams():
    """Calibration recovers beams from directions: SensorSpec.beam_index(points) == beam_index."""
    rig = Rig(demo_clip_path("wave"), seed=2, room="random")
    scan = rig.scan(10)
    assert len(scan.points) > 5000
    np.testing.assert_array_equal(SPEC.beam_index(scan.points), scan.beam_index)
    d = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
    np.testing.assert_allclose(d, SPEC.beam_directions()[scan.beam_index], atol=1e-6)
    assert scan.points.dtype == np.float32 and scan.beam_index.dtype == np.int32


def test_range_noise_dropout_and_max_range():
    mount = Mount((0.0, 1.0, 0.0))
    wall = Room((Box("wall", (0.0, 1.0, 4.05), (20.0, 20.0, 0.1)),))
    clean = VirtualLidarSensor(SPEC, mount, wall.mesh(), None, CLEAN)
    t, _ = clean.true_ranges(None)
    assert np.isfinite(t).all()  # the wall fills the whole view
    noisy = VirtualLidarSensor(SPEC, mount, wall.mesh(), None, LidarNoise(range_std=0.02, dropout=0.1))
    scan = noisy.scan(None, np.random.default_rng(0))
    kept = len(scan.points) / SPEC.n_beams
    assert 0.88 < kept < 0.92
    err = np.linalg.norm(scan.points, axis=1) - t[scan.beam_index]
    assert abs(err.mean()) < 0.002 and err.std() == pytest.approx(0.02, rel=0.05)
    far = Room((Box("wall", (0.0, 1.0, 13.05), (60.0, 60.0, 0.1)),))  # beyond the 12 m max range
    assert len(_hit_points(far, mount)) == 0


def test_bad_noise_and_mount():
    with pytest.raises(ValueError, match="dropout must be a probability in \\[0, 1\\), got 1.5"):
        LidarNoise(dropout=1.5)
    with pytest.raises(ValueError, match="range_std"):
        LidarNoise(range_std=-0.1)
    with pytest.raises(ValueError, match="Mount.position must be 3 finite numbers"):
        Mount((0.0, np.inf, 0.0))
    with pytest.raises(ValueError, match="pitch_deg must be within"):
        Mount((0.0, 1.0, 0.0), pitch_deg=95)
    with pytest.raises(ValueError, match="method must be one of"):
        VirtualLidarSensor(SPEC, Mount((0.0, 1.0, 0.0)), None, None, method="fast")


@pytest.fixture(scope="module")
def walk_rig():
    return Rig(demo_clip_path("walk"), seed=4, body="random", distance=3.0, heading_deg=90.0, room="random")


def test_instanced_casting_equals_rebuilding_the_body(walk_rig):
    rig = walk_rig
    ref = VirtualLidarSensor(rig.spec, rig.placement.mount, rig.room.mesh(), rig.body, rig.noise, method="rebuild")
    n_fg, n_diff = 0, 0
    for k in range(0, rig.n_clip_frames, 5):
        t_fast, fg_fast = rig.sensor.true_ranges(rig.pose(k))
        t_ref, fg_ref = ref.true_ranges(rig.pose(k))
        both = fg_fast & fg_ref
        np.testing.assert_allclose(t_fast[both], t_ref[both], atol=1e-4)
        n_fg += fg_ref.sum()
        n_diff += (fg_fast != fg_ref).sum()  # only rays grazing a silhouette edge may differ
    assert n_fg > 3000 and n_diff <= 0.002 * n_fg


def test_body_beams_hold_every_beam_that_hits(walk_rig):
    """The angular box misses nothing: cast every beam at the posed body and compare."""
    rig = walk_rig
    for k in (0, 60, 120):
        V = rig.body_vertices(k)
        scene = _scene_of(V, rig.body.triangles)
        t_all = scene.cast_rays(o3d.core.Tensor(rig.sensor._rays))["t_hit"].numpy()
        hits = np.flatnonzero(np.isfinite(t_all))
        assert len(hits) > 20  # the body is in view
        assert np.isin(hits, rig.sensor.body_beams(V)).all()


def _scene_of(vertices, triangles):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


@pytest.mark.parametrize("noise", [CLEAN, LidarNoise(range_std=0.015, dropout=0.01)])
def test_foreground_flags_mark_the_body_and_only_the_body(walk_rig, noise):
    rig = walk_rig
    k = 70
    sensor = VirtualLidarSensor(rig.spec, rig.placement.mount, rig.room.mesh(), rig.body, noise)
    scan = sensor.scan(rig.pose(k), np.random.default_rng(0))
    T = rig.placement.mount.T_world_sensor()
    g = (scan.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    body = _scene_of(rig.body_vertices(k), rig.body.triangles)
    room = _scene_of(*rig.room.mesh())
    d_body = body.compute_distance(o3d.core.Tensor(g)).numpy()
    d_room = room.compute_distance(o3d.core.Tensor(g)).numpy()
    tol = 1e-3 + 5 * noise.range_std
    fg = scan.foreground
    assert fg.sum() > 150 and (~fg).sum() > 5000
    assert np.all(d_body[fg] < tol)  # performer returns are on the body surface
    assert np.all(d_room[~fg] < tol)  # the others are on the room's
    # and the body is not nearer than the room along any background beam
    t_body = body.cast_rays(o3d.core.Tensor(sensor._rays[scan.beam_index[~fg]]))["t_hit"].numpy()
    assert np.all(t_body >= sensor.room_range[scan.beam_index[~fg]])
    assert not sensor.scan(None, np.random.default_rng(0)).foreground.any()  # the empty room


def test_body_beside_the_sensor_is_cast_against_every_beam(walk_rig):
    """A body reaching beside or behind the sensor (angles wrap) is cast against all beams."""
    rig = walk_rig
    pelvis = rig.g_positions[30, 1]
    mount = Mount(tuple(pelvis + [0.25, 0.0, 0.0]), yaw_deg=-60.0)  # at the performer's side
    fast = VirtualLidarSensor(rig.spec, mount, None, rig.body, CLEAN, method="instanced")
    ref = VirtualLidarSensor(rig.spec, mount, None, rig.body, CLEAN, method="rebuild")
    V = rig.body_vertices(30)
    assert len(fast.body_beams(V)) == SPEC.n_beams
    t_fast, fg_fast = fast.true_ranges(rig.pose(30))
    t_ref, fg_ref = ref.true_ranges(rig.pose(30))
    assert fg_fast.sum() > 1000
    np.testing.assert_array_equal(fg_fast, fg_ref)
    np.testing.assert_allclose(t_fast[fg_fast], t_ref[fg_ref], atol=1e-5)


def test_floor_only_room_sees_the_floor_below_the_horizon():
    mount = Mount((0.0, 1.0, 0.0), pitch_deg=0.0)
    p = _hit_points(floor_only(floor_y=0.0), mount)
    assert len(p) > 0 and np.all(p[:, 2] < 0)
    np.testing.assert_allclose(p[:, 2], -1.0, atol=1e-4)  # the floor is 1 m below the sensor


def test_a_sensor_alive_at_exit_does_not_fail_the_process(tmp_path):
    """Open3D ends a process with status 1 if its tensors are alive at exit (it calls them leaks).

    A server's virtual source thread still holds its sensor when the process ends, so the sensor
    must keep no Open3D tensor (nor a view into one) after construction and after a scan.
    """
    import subprocess
    import sys

    script = tmp_path / "hold.py"
    script.write_text(
        "import threading, time\n"
        "import numpy as np\n"
        "from sim.assets import demo_clip_path\n"
        "from sim.session import Rig\n"
        "ready = threading.Event()\n"
        "def hold():\n"
        "    rig = Rig(demo_clip_path(), seed=1, room='random')\n"
        "    rig.scan(0, np.random.default_rng(0))\n"
        "    ready.set()\n"
        "    while True:\n"
        "        time.sleep(1)\n"
        "threading.Thread(target=hold, daemon=True).start()\n"
        "assert ready.wait(60)\n"
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "Memory Statistics" not in done.stdout + done.stderr
