"""Recorder: incremental MCAP writing, reading back (also torn files), repair, BVH export."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from server_doubles import wait_until

from formats.recording import (
    POINTS_TOPIC,
    Recorder,
    RecordingError,
    decode_point_cloud,
    encode_point_cloud,
    is_complete,
    iter_recording_frames,
    read_recording,
    repair_recording,
)
from model.kinematics import forward_kinematics
from model.pose import PoseFrame
from model.rotations import quat_from_axis_angle, quat_mul
from model.skeleton import BANDAI_JOINTS, bandai_skeleton, bandai_tpose_rotations
from server.export import export_bvh, recording_motion
from server.hub import FrameResult

ROOT = Path(__file__).resolve().parents[1]


def T_demo() -> np.ndarray:
    """A sensor 1.2 m up, pitched down 10 degrees: sensor (x fwd, y left, z up) -> world (y up)."""
    base = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])  # rows: world x <- sensor y, y <- z, z <- x
    a = np.radians(10)
    pitch = np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = pitch @ base
    T[:3, 3] = [0, 1.2, 0]
    return T


def make_frames(n: int, seed: int = 0, *, start: float = 100.0, calibration=None) -> list[FrameResult]:
    """n synthetic 20 Hz frames: points, a person mask, and a walking-ish pose every frame but one."""
    rng = np.random.default_rng(seed)
    sk = bandai_skeleton()
    T = T_demo()
    tpose = bandai_tpose_rotations()
    out = []
    for i in range(n):
        s = rng.uniform([1, -2, -1], [6, 2, 1.5], size=(300 + i, 3)).astype(np.float32)
        w = (s.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        fg = rng.random(len(s)) < 0.3
        pose = None
        if i != 5:  # frame 5: person lost
            l_rot = quat_mul(quat_from_axis_angle(0.3 * np.sin(0.2 * i + np.arange(22))[:, None]
                                                  * np.array([0.3, 1.0, 0.5])), tpose)
            offsets = sk.offsets * (1 + 0.002 * rng.standard_normal((22, 1)))  # predicted: a little noise
            root = np.array([0.05 * i, 0.93, 2.0 + 0.02 * i])  # the pelvis walks
            pose = PoseFrame(root, l_rot, offsets, np.array([0.8, 0.2]), np.zeros((22, 3)))
            pose.positions = forward_kinematics(sk.parents, pose.l_translations(), l_rot)[0]
        out.append(FrameResult("demo", 10 + i, start + i / 20, s, w, fg, pose, {"total": 5.0 + i}, "tracking",
                               calibration=calibration))
    return out


def record(path: Path, frames: list[FrameResult], **kw) -> Recorder:
    rec = Recorder(path, "demo", skeleton={"type": "skeleton", "joint_names": list(BANDAI_JOINTS),
                                           "parents": bandai_skeleton().parents.tolist()}, **kw)
    for f in frames:
        rec.offer(f)
    rec.stop()
    return rec


def test_point_cloud_round_trip_and_bad_messages():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(17, 3)).astype(np.float32)
    fg = rng.random(17) < 0.5
    for mask in (fg, None):
        msg = json.loads(json.dumps(encode_point_cloud("s", 1.5, pts, mask)))
        assert msg["point_stride"] == (13 if mask is not None else 12)
        p2, f2 = decode_point_cloud(msg)
        np.testing.assert_array_equal(p2, pts)
        assert (f2 is None) if mask is None else np.array_equal(f2, mask)
    bad = encode_point_cloud("s", 0.0, pts, None)
    bad["data"] = bad["data"][:-8]
    with pytest.raises(RecordingError, match="whole number|malformed"):
        decode_point_cloud(bad)
    bad = encode_point_cloud("s", 0.0, pts, None)
    bad["fields"][0]["type"] = 8
    with pytest.raises(RecordingError, match="float32"):
        decode_point_cloud(bad)


class Cal:
    """The parts of calibration.store.Calibration the recorder reads."""

    def __init__(self, h: float, T: np.ndarray | None = None) -> None:
        self.h = h
        self.T_world_sensor = T_demo() if T is None else T

    def to_dict(self, inline_background=True):
        return {"format": "movin.calibration", "height": self.h, "inline": inline_background}


def test_the_sensor_pose_is_the_calibration_of_the_frame(tmp_path):
    """/tf carries T_world_sensor of the calibration each frame was processed with, once per change."""
    T2 = T_demo()
    T2[1, 3] = 1.5
    frames = make_frames(4, calibration=Cal(1.2)) + make_frames(4, start=101.0, calibration=Cal(1.5, T2))
    record(tmp_path / "r.mcap", frames)
    got = read_recording(tmp_path / "r.mcap")
    assert [t for t, _ in got.transforms] == pytest.approx([100.0, 101.0])
    np.testing.assert_allclose(got.transforms[0][1], T_demo(), atol=1e-12)
    np.testing.assert_allclose(got.transforms[1][1], T2, atol=1e-12)


def test_write_and_read_back(tmp_path):
    frames = make_frames(30, calibration=Cal(1.2))
    rec = record(tmp_path / "r.mcap", frames)
    assert rec.stats.frames == 30 and rec.stats.poses == 29 and rec.stats.dropped == 0
    assert is_complete(tmp_path / "r.mcap")
    got = read_recording(tmp_path / "r.mcap")
    assert got.complete and got.sensor == "demo" and got.skeleton["joint_names"][1] == "Hips"
    assert [f.seq for f in got.frames] == [f.seq for f in frames]
    for a, b in zip(got.frames, frames, strict=True):
        np.testing.assert_array_equal(a.s_points, b.s_points)
        np.testing.assert_array_equal(a.foreground, b.foreground)
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-9)
    live = [f for f in frames if f.pose is not None]
    assert len(got.poses) == len(live)
    for a, b in zip(got.poses, live, strict=True):
        assert a.seq == b.seq and a.timestamp == b.timestamp and a.state == "tracking"
        np.testing.assert_array_equal(a.rotations, b.pose.rotations)  # JSON keeps doubles exactly
        np.testing.assert_array_equal(a.positions, b.pose.positions)
    assert len(got.transforms) == 1 and len(got.calibrations) == 1  # one calibration, the sensor did not move
    np.testing.assert_allclose(got.transforms[0][1], T_demo(), atol=1e-12)
    stream = list(iter_recording_frames(tmp_path / "r.mcap"))
    assert len(stream) == 30
    assert stream[3][0] == pytest.approx(frames[3].timestamp, abs=1e-9)
    np.testing.assert_array_equal(stream[3][1], frames[3].s_points)


def test_opens_in_the_mcap_seeking_reader(tmp_path):
    """A finished file has a summary: what Foxglove and `mcap info` read first."""
    from mcap.reader import make_reader

    record(tmp_path / "r.mcap", make_frames(10))
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0) for c in summary.channels.values()}
        schemas = {s.name for s in summary.schemas.values()}
    assert topics[POINTS_TOPIC.format(sensor="demo")] == 10
    assert {"foxglove.PointCloud", "foxglove.FrameTransform", "movin.Pose"} <= schemas


def test_refuses_to_overwrite_and_reports_bad_files(tmp_path):
    record(tmp_path / "r.mcap", make_frames(2))
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / "r.mcap", "demo")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_recording(tmp_path / "junk.mcap")
    with pytest.raises(RecordingError, match="does not exist"):
        read_recording(tmp_path / "missing.mcap")
    with pytest.raises(ValueError, match="flush_interval"):
        Recorder(tmp_path / "x.mcap", "demo", flush_interval=0)


def test_torn_file_reads_up_to_the_last_flush_and_repairs(tmp_path):
    path = tmp_path / "r.mcap"
    rec = Recorder(path, "demo", flush_interval=0.02)
    for i, f in enumerate(make_frames(40)):
        rec.offer(f)
        if i % 5 == 4:  # the writer flushes what it has: a chunk every five frames
            flushed = rec.stats.flushes
            assert wait_until(lambda n=flushed: rec.stats.flushes > n), "the writer did not flush"
    rec.stop()
    assert rec.stats.flushes >= 5
    data = path.read_bytes()
    # Cut inside the data section: what a kill between two flushes leaves (no summary, torn chunk).
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.6)])
    assert not is_complete(torn)
    got = read_recording(torn)
    assert not got.complete
    assert 0 < len(got.frames) < 40
    n = len(got.frames)
    kept = repair_recording(torn)
    assert kept > 0 and is_complete(torn)
    again = read_recording(torn)
    assert again.complete and len(again.frames) == n
    assert repair_recording(path) == -1  # complete files are left alone


KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {tests!r})
    from test_recorder import make_frames
    from formats.recording import Recorder
    frames = make_frames(400)
    rec = Recorder({path!r}, "demo")
    t0 = time.perf_counter()
    for i, f in enumerate(frames):
        rec.offer(f)
        print(f.seq, flush=True)
        time.sleep(max(0.0, t0 + (i + 1) / 20 - time.perf_counter()))
""")


def test_sigkill_mid_recording_loses_at_most_one_second(tmp_path):
    path = tmp_path / "killed.mcap"
    script = KILL_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests"), path=str(path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    offered = []
    t_end = time.perf_counter() + 15
    while len(offered) < 50 and time.perf_counter() < t_end:  # 2.5 s of recording
        line = proc.stdout.readline()
        if not line:
            break
        offered.append(int(line))
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    assert len(offered) >= 50, "the recording subprocess did not run"
    got = read_recording(path)
    assert not got.complete
    seqs = [f.seq for f in got.frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "frames missing in the middle"
    lost = offered[-1] - seqs[-1]
    print(f"SIGKILL writer: {len(seqs)} frames kept, {lost} lost")
    assert lost <= 20, f"{lost} frames (> 1 s at 20 Hz) lost to the kill"


def test_bvh_export_matches_streamed_poses(tmp_path):
    bvhio = pytest.importorskip("bvhio")
    frames = make_frames(40)
    record(tmp_path / "r.mcap", frames)
    out = export_bvh(tmp_path / "r.mcap", tmp_path / "r.bvh")
    h = bvhio.readAsHierarchy(str(out))
    layout = [j for j, _, _ in h.layout()]
    assert [j.Name for j in layout] == list(BANDAI_JOINTS)
    text = out.read_text()
    assert "Frames: 40" in text and "Frame Time: 0.05000000" in text  # frame 5 (no person) bridged
    live = {f.seq - frames[0].seq: f.pose for f in frames if f.pose is not None}
    worst = 0.0
    for k, pose in live.items():
        h.loadPose(k)
        ref = np.array([list(j.PositionWorld) for j in layout]) * 0.01  # cm -> m
        worst = max(worst, np.abs(ref - pose.positions).max())
    # the export keeps one skeleton (median offsets) where the model predicts per-frame ones: the
    # streamed poses here jitter their offsets by 0.2 %; a wrong rotation would be off by decimetres
    assert worst < 0.01, f"BVH FK is {worst * 1000:.1f} mm from the streamed poses"


def test_bvh_export_is_exact_for_a_fixed_skeleton(tmp_path):
    """With constant offsets the exported motion's FK reproduces the poses to float precision."""
    frames = make_frames(12)
    sk = bandai_skeleton()
    fixed = []
    for f in frames:
        if f.pose is None:
            fixed.append(f)
            continue
        pose = f.pose.copy(offsets=sk.offsets.copy())
        pose.positions = forward_kinematics(sk.parents, pose.l_translations(), pose.rotations)[0]
        fixed.append(FrameResult(f.sensor, f.seq, f.timestamp, f.s_points, f.w_points, f.foreground,
                                 pose, {}, f.state))
    record(tmp_path / "r.mcap", fixed)
    m = recording_motion(read_recording(tmp_path / "r.mcap"))
    assert m.n_frames == 12 and m.frame_time == 0.05
    g = m.global_positions()
    for k, f in enumerate(fixed):
        if f.pose is not None:
            np.testing.assert_allclose(g[k], f.pose.positions, atol=1e-9)
    # the bridged frame's root (on the floor under the pelvis, the wire form) lies between its neighbours
    mid = (fixed[4].pose.wire_root + fixed[6].pose.wire_root) / 2
    np.testing.assert_allclose(m.l_translations[5, 0], mid, atol=1e-12)


def test_bvh_export_without_poses_says_so(tmp_path):
    frames = [FrameResult("demo", i, i / 20, np.zeros((4, 3), np.float32), None, None, None, {}, "no_calibration")
              for i in range(3)]
    record(tmp_path / "r.mcap", frames)
    with pytest.raises(RecordingError, match="no poses"):
        export_bvh(tmp_path / "r.mcap", tmp_path / "r.bvh")


def test_calibration_is_recorded_when_it_changes(tmp_path):
    """Each frame carries the calibration it was processed with: the writer records the change at
    the first frame of the new one, however late it gets to the frames (no race to hide)."""
    first, second = Cal(1.0), Cal(1.5)
    frames = make_frames(3, calibration=first) + make_frames(3, start=100.15, calibration=second)
    rec = Recorder(tmp_path / "r.mcap", "demo")
    for f in frames:
        rec.offer(f)
    rec.stop()
    got = read_recording(tmp_path / "r.mcap")
    assert [c["height"] for _, c in got.calibrations] == [1.0, 1.5]
    assert got.calibrations[0][1]["inline"] is True
    assert [t for t, _ in got.calibrations] == pytest.approx([frames[0].timestamp, frames[3].timestamp])


# --- the REST API on a real server ---------------------------------------------------------------


class Feeder(threading.Thread):
    """A sensor driver: MOVL frames at 20 Hz over WS /ws/lidar/{sensor}; ``frames`` can be swapped live."""

    def __init__(self, url: str, frames: list[np.ndarray], rate: float = 20.0) -> None:
        super().__init__(daemon=True)
        self.url, self.frames, self.rate = url, frames, rate
        self.stop_event = threading.Event()
        self.sent = 0
        self.error: Exception | None = None

    def run(self) -> None:
        from websockets.sync.client import connect

        from formats.protocol import encode_lidar_frame

        t0 = time.perf_counter()
        try:
            with connect(self.url, max_size=None) as ws:
                while not self.stop_event.is_set():
                    frames = self.frames
                    ws.send(encode_lidar_frame(1000.0 + self.sent / self.rate, frames[self.sent % len(frames)]))
                    self.sent += 1
                    time.sleep(max(0.0, t0 + self.sent / self.rate - time.perf_counter()))
        except Exception as e:  # noqa: BLE001 - the server went away (the kill test)
            self.error = e


class PoseListener(threading.Thread):
    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.messages: list[dict] = []
        self.stop_event = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.url) as ws:
                while not self.stop_event.is_set():
                    try:
                        self.messages.append(json.loads(ws.recv(timeout=0.5)))
                    except TimeoutError:
                        continue
        except Exception:  # noqa: BLE001 - the server went away
            pass

    def poses(self) -> list[dict]:
        return [m for m in self.messages if m.get("type") == "pose"]


def calibrate_and_track(base: str, ws: str, sensor: str = "x", *, person: bool = True) -> tuple[Feeder, PoseListener]:
    """Empty room -> ground + background over REST -> a person walks; returns the running feeder."""
    import httpx

    from tests.server_doubles import scene

    sc = scene()
    feeder = Feeder(f"{ws}/ws/lidar/{sensor}", sc.empty)
    feeder.start()

    def frames_in() -> int:
        r = httpx.get(f"{base}/api/sensors/{sensor}")
        return r.json()["frames_in"] if r.status_code == 200 else 0

    wait_until(lambda: frames_in() >= 12)  # the session opens (model load) while the first frames wait
    r = httpx.post(f"{base}/api/sensors/{sensor}/calibration/background",
                   json={"frames": 8, "ground": True, "wait": True, "timeout_s": 20}, timeout=30)
    assert r.status_code == 200, (r.text, feeder.error)
    listener = PoseListener(f"{ws}/ws/pose/{sensor}?format=json")
    listener.start()
    if person:
        feeder.frames = sc.people
        assert wait_until(listener.poses), "no poses after calibration"
    return feeder, listener


class MovingEstimator:
    """Stands in for model.runtime.PoseEstimator with its conventions: root_position is the pelvis,
    joint_Root stays at the origin, positions are the FK of the pose; the limbs swing each step."""

    def __init__(self) -> None:
        self.skeleton = bandai_skeleton()
        self.steps = 0

    def reset(self) -> None:
        self.steps = 0  # the swing depends on the steps since the reset: history matters, as in the model

    def step(self, sampled: np.ndarray, valid: np.ndarray) -> PoseFrame:
        self.steps += 1
        sk = self.skeleton
        root = sampled[valid].mean(axis=0) if valid.any() else np.zeros(3)
        root = root * [1, 0, 1] + [0, 0.93, 0]
        swing = 0.4 * np.sin(0.3 * self.steps + np.arange(sk.n_joints))[:, None] * np.array([1.0, 0.3, 0.5])
        rot = quat_mul(quat_from_axis_angle(swing), bandai_tpose_rotations())
        rot[0] = [0, 0, 0, 1]
        pose = PoseFrame(root, rot, sk.offsets.copy(), np.array([0.9, 0.1]), np.zeros((sk.n_joints, 3)))
        pose.positions = forward_kinematics(sk.parents, pose.l_translations(root="origin"), rot)[0]
        return pose


@pytest.fixture
def live(tmp_path):
    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path, port=0)
    srv = ServerThread(create_app(settings, estimator_factory=lambda: (MovingEstimator(), None)), settings).start()
    yield srv
    srv.stop()


def test_recording_api_round_trip(live, tmp_path):
    import httpx

    bvhio = pytest.importorskip("bvhio")
    feeder, listener = calibrate_and_track(live.url, live.ws_url)
    try:
        # the last pose streamed before the request: the recording holds nothing older (the
        # client can only lag behind the server, so this bound does not depend on the load)
        seq0 = listener.poses()[-1]["seq"]
        r = httpx.post(f"{live.url}/api/sensors/x/recordings")
        assert r.status_code == 201, r.text
        rid = r.json()["id"]
        assert r.json()["active"] is True
        assert httpx.post(f"{live.url}/api/sensors/x/recordings").status_code == 409
        assert httpx.post(f"{live.url}/api/sensors/nobody/recordings").status_code == 404
        assert wait_until(lambda: sum(p["seq"] > seq0 for p in listener.poses()) >= 30), "poses stopped"
        assert wait_until(lambda: httpx.get(f"{live.url}/api/recordings").json()[0]["frames"] > 0)
        listed = httpx.get(f"{live.url}/api/recordings").json()
        assert listed[0]["id"] == rid and listed[0]["active"]
        r = httpx.post(f"{live.url}/api/sensors/x/recordings/stop")
        assert r.status_code == 200, r.text
        info = r.json()
    finally:
        feeder.stop_event.set()
        listener.stop_event.set()
    assert info["complete"] and not info["active"] and info["poses"] >= 25 and info["frames"] >= info["poses"]
    assert httpx.post(f"{live.url}/api/sensors/x/recordings/stop").status_code == 409
    r = httpx.get(f"{live.url}/api/recordings/{rid}.bvh")
    assert r.status_code == 200 and r.text.startswith("HIERARCHY")
    (tmp_path / "dl.bvh").write_text(r.text)
    h = bvhio.readAsHierarchy(str(tmp_path / "dl.bvh"))
    layout = [j for j, _, _ in h.layout()]
    assert [j.Name for j in layout] == list(BANDAI_JOINTS)
    rec = read_recording(tmp_path / "recordings" / f"{rid}.mcap")
    span = round((rec.poses[-1].timestamp - rec.poses[0].timestamp) * 20) + 1
    assert f"Frames: {span}" in r.text, "one BVH frame per 50 ms from the first pose to the last"
    assert "Frame Time: 0.05000000" in r.text
    streamed = {m["seq"]: m for m in listener.poses()}
    checked = 0
    t0 = rec.poses[0].timestamp
    for p in rec.poses:
        k = round((p.timestamp - t0) * 20)  # the BVH frame of this pose (frames dropped live are bridged)
        m = streamed.get(p.seq)
        if m is None:
            continue
        # what was streamed is what was recorded (float32 on the wire) ...
        np.testing.assert_allclose(np.array(m["rotations"]), p.rotations, atol=1e-6)
        np.testing.assert_allclose(np.array(m["root_position"]), p.wire_root, atol=1e-6)
        # ... and the BVH's FK lands on the joints the server computed for that pose
        h.loadPose(k)
        ref = np.array([list(j.PositionWorld) for j in layout]) * 0.01
        assert np.abs(ref - p.positions).max() < 1e-4, f"seq {p.seq}: BVH FK differs from the streamed pose"
        checked += 1
    assert checked >= 20 and rec.poses[0].seq > seq0
    assert httpx.get(f"{live.url}/api/recordings/{rid}.mcap").content[:8] == b"\x89MCAP0\r\n"
    r60 = httpx.get(f"{live.url}/api/recordings/{rid}.bvh", params={"rate": 60})  # the display-rate stream
    assert r60.status_code == 200 and "Frame Time: 0.01666667" in r60.text
    assert (tmp_path / "recordings" / f"{rid}.60hz.bvh").is_file()
    assert httpx.get(f"{live.url}/api/recordings/{rid}.bvh", params={"rate": 30}).status_code == 422
    assert httpx.get(f"{live.url}/api/recordings/nope.bvh").status_code == 404
    assert httpx.delete(f"{live.url}/api/recordings/{rid}").status_code == 204
    assert httpx.get(f"{live.url}/api/recordings").json() == []


def test_recording_writes_need_the_token(tmp_path):
    import httpx

    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings
    from tests.server_doubles import fake_factory

    settings = Settings(data_dir=tmp_path, port=0, token="s3cret")
    with ServerThread(create_app(settings, estimator_factory=fake_factory()), settings) as srv:
        assert httpx.post(f"{srv.url}/api/sensors/x/recordings").status_code == 401
        assert httpx.post(f"{srv.url}/api/sensors/x/recordings?token=wrong").status_code == 401
        ok = httpx.post(f"{srv.url}/api/sensors/x/recordings", headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 404  # authorised; the sensor is simply not connected
        assert httpx.get(f"{srv.url}/api/recordings").status_code == 200  # reading stays open


SERVER_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {root!r})
    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings
    from tests.server_doubles import fake_factory
    settings = Settings(data_dir={data!r}, port=0)
    srv = ServerThread(create_app(settings, estimator_factory=fake_factory()), settings).start()
    print(srv.port, flush=True)
    import time
    while True:
        time.sleep(1)
""")


@pytest.mark.slow
def test_sigkill_server_mid_recording(tmp_path):
    """A real server process killed mid-recording leaves a readable file missing at most 1 s."""
    import httpx

    script = SERVER_SCRIPT.format(root=str(ROOT), data=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline())
        base, ws = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}"
        feeder, listener = calibrate_and_track(base, ws)
        seq0 = listener.poses()[-1]["seq"]
        rid = httpx.post(f"{base}/api/sensors/x/recordings").json()["id"]
        # 2.5 s of recording streamed (a flush every 0.5 s), then the kill
        assert wait_until(lambda: sum(p["seq"] > seq0 for p in listener.poses()) >= 50, 30), "poses stopped"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        feeder.stop_event.set()
        listener.stop_event.set()
    finally:
        if proc.poll() is None:
            proc.kill()
    path = tmp_path / "recordings" / f"{rid}.mcap"
    assert not is_complete(path)
    rec = read_recording(path)
    assert not rec.complete and rec.poses
    streamed = [m["seq"] for m in listener.poses()]
    last_live = max(streamed)
    first = rec.frames[0].seq
    seqs = [f.seq for f in rec.frames]
    assert seqs == list(range(first, first + len(seqs))), "frames missing in the middle"
    lost = last_live - seqs[-1]
    print(f"SIGKILL server: {len(seqs)} frames kept, last pose streamed seq {last_live}, {lost} lost")
    assert lost <= 20, f"{lost} frames (> 1 s at 20 Hz) lost to the kill"
    # the next server start repairs the file
    from server.recordings import Recordings

    Recordings(tmp_path / "recordings", hub=None).repair_all()
    assert is_complete(path) and len(read_recording(path).frames) == len(seqs)


def _estimator_factory():
    """The real model when weights exist (shipped, or MOVIN_DEMO_CHECKPOINT), else the stand-in."""
    from model.runtime import SHIPPED

    checkpoint = os.environ.get("MOVIN_DEMO_CHECKPOINT") or (str(SHIPPED) if SHIPPED.exists() else None)
    if checkpoint is None:
        return (lambda: (MovingEstimator(), None)), "stand-in estimator (no model weights yet)"
    from tracker import load_estimator

    return (lambda: load_estimator(checkpoint)), f"model {checkpoint}"


@pytest.mark.slow
def test_replay_through_the_offline_pipeline_reproduces_live_poses(tmp_path):
    """Record a take live, re-solve it with `movin infer`'s pipeline: the same poses to 1 mm."""
    import httpx

    from evaluation.infer import infer, load_source, source_calibration
    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings
    from tests.server_doubles import scene

    factory, what = _estimator_factory()
    settings = Settings(data_dir=tmp_path, port=0)
    srv = ServerThread(create_app(settings, estimator_factory=factory), settings).start()
    try:
        feeder, listener = calibrate_and_track(srv.url, srv.ws_url, person=False)
        # the take starts in the empty room, so live and offline both meet the person fresh
        rid = httpx.post(f"{srv.url}/api/sensors/x/recordings").json()["id"]
        sent = feeder.sent
        assert wait_until(lambda: feeder.sent >= sent + 10)  # half a second of the empty room in the take
        feeder.frames = scene().people
        wait_until(lambda: len(listener.poses()) >= 40, 20)
        info = httpx.post(f"{srv.url}/api/sensors/x/recordings/stop").json()
        feeder.stop_event.set()
        listener.stop_event.set()
    finally:
        srv.stop()
    path = tmp_path / "recordings" / f"{rid}.mcap"
    rec = read_recording(path)
    assert info["poses"] >= 30 and rec.calibration is not None
    src = load_source(path)
    estimator, ik = factory()
    from tracker import LiveTracker, make_body_scale, make_smoother

    # as `movin infer` runs it: smoothing and body scale on, like the live server's defaults
    tracker = LiveTracker(estimator, ik=ik, smoother=make_smoother(estimator), body_scale=make_body_scale(estimator))
    offline = [r.pose for r in infer(src, source_calibration(src, None), tracker)]
    live = {p.seq: p for p in rec.poses}
    seqs = [f.seq for f in rec.frames]
    worst, compared = 0.0, 0
    for i, pose in enumerate(offline):
        if seqs[i] in live:
            assert pose is not None, f"frame {seqs[i]}: a live pose, none offline"
            worst = max(worst, float(np.abs(pose.positions - live[seqs[i]].positions).max()))
            compared += 1
    print(f"replay ({what}): {compared} poses, worst joint difference {worst * 1000:.4f} mm")
    assert compared >= 30 and worst < 1e-3


def test_the_sensor_profile_travels_in_the_recording(tmp_path):
    """A calibration made for a sensor profile names it in the recording's metadata and
    in the calibration document the recording carries."""
    from calibration.store import Calibration

    cal = Calibration().with_parameters(sensor_profile={"name": "os1-64"})
    record(tmp_path / "r.mcap", make_frames(3, calibration=cal), calibration=cal)
    got = read_recording(tmp_path / "r.mcap")
    assert got.meta["sensor_profile"] == "os1-64"
    assert got.calibration["parameters"]["sensor_profile"] == {"name": "os1-64"}
    record(tmp_path / "plain.mcap", make_frames(3))
    assert "sensor_profile" not in read_recording(tmp_path / "plain.mcap").meta


def test_bvh_export_at_60_is_the_display_rate_stream(tmp_path):
    """A recording keeps its 20 Hz poses; its 60 Hz export is what a ?rate=60 client was shown
    (tracker.upsample's causal path), on the 60 Hz grid from the first pose."""
    from model.bvh import read_bvh
    from tracker.upsample import display_rate_poses

    frames = make_frames(20)
    record(tmp_path / "r.mcap", frames)
    rec = read_recording(tmp_path / "r.mcap")
    assert len(rec.poses) == 19  # the 20 Hz poses, not 60 Hz ones
    out = export_bvh(rec, tmp_path / "r60.bvh", fps=60.0, upsample=True)
    m = read_bvh(out)
    assert m.frame_time == pytest.approx(1 / 60, abs=1e-7) and m.n_frames == 3 * 19 + 3  # + the forecast tail
    times, poses = display_rate_poses([(f.timestamp, f.pose) for f in frames if f.pose is not None])
    assert len(poses) == m.n_frames and all(p is not None for p in poses)
    motion = recording_motion(rec, fps=60.0, upsample=True)
    for k in (0, 9, 30, 58):
        np.testing.assert_allclose(motion.l_rotations[k], poses[k].rotations, atol=1e-9)
