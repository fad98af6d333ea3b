"""SOURCE strings: the registry opens each scheme's module lazily; a missing library fails that
scheme alone, at once, naming the extra; sim:, replay: and realsense's depth projection."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formats import sources
from formats.sources import MissingExtra, SourceError
from sensors import open_source
from sensors.realsense import depth_to_points, stride_for

ROOT = Path(__file__).resolve().parents[1]


def test_unknown_schemes_list_the_known_ones():
    with pytest.raises(SourceError, match=r"unknown scheme 'kinect'; expected one of sim:CLIP.bvh, .*ros:BAG"):
        open_source("kinect:0")
    with pytest.raises(SourceError, match="unknown scheme"):
        open_source("run.bag")
    assert sources.is_source("ros:x.bag") and not sources.is_source("session.npz")
    assert not sources.is_source("C:/data/x.npz")


def test_a_missing_vendor_library_names_the_extra(monkeypatch):
    # pyrealsense2 is absent here (or hidden): the scheme fails at once, naming the extra
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingExtra, match=r"realsense:: needs the Python package 'pyrealsense2'.*\.\[realsense\]"):
        open_source("realsense:")
    monkeypatch.setitem(sys.modules, "rosbags", None)
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(MissingExtra, match=r"\.\[ros\]") as info:
        open_source("ros:run.bag")
    assert info.value.extra == "ros"


def test_a_module_whose_import_fails_on_a_vendor_library_fails_its_scheme_only(monkeypatch):
    def fail_import(name, *args, **kwargs):
        if name == "sensors.ouster":
            raise ModuleNotFoundError("No module named 'ouster'", name="ouster")
        return real(name, *args, **kwargs)

    real = importlib.import_module
    monkeypatch.setattr(importlib, "import_module", fail_import)
    with pytest.raises(MissingExtra, match=r"ouster:os-1\.local: needs .*'ouster'.*\.\[ouster\]"):
        open_source("ouster:os-1.local")
    monkeypatch.setattr(importlib, "import_module", real)


def test_a_scheme_whose_module_is_absent_says_so(monkeypatch):
    monkeypatch.setitem(sources.SCHEMES, "nope", sources.Scheme("nope", "sensors.nope", None, "nope:X", ""))
    with pytest.raises(SourceError, match=r"the 'nope' source is not part of this build \(no module sensors.nope\)"):
        open_source("nope:x")


def test_the_package_imports_no_server_and_no_vendor_library():
    code = ("import sys, sensors, sensors.ros, sensors.pcd, sensors.realsense, sensors.clock, sensors.virtual, "
            "sensors.replay; bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('server', 'fastapi', 'rosbags', 'pyrealsense2', 'ouster', 'velodyne_decoder')); print(bad)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_sim_source_plays_the_clip_after_an_empty_room():
    from sim.assets import demo_clip_path

    source = open_source(f"sim:{demo_clip_path()}")
    frames = []
    for frame in source.frames():
        frames.append(frame)
        if len(frames) == 22:
            break
    source.close()
    assert source.empty_frames == 20 and source.rate_hz == 20.0 and not source.live
    assert [f.timestamp for f in frames[:3]] == pytest.approx([0.0, 0.05, 0.1])
    assert all(f.points.dtype == np.float32 and f.points.shape[1] == 3 and len(f.points) > 1000 for f in frames)
    with pytest.raises(SourceError, match="no such BVH file"):
        open_source("sim:absent.bvh")


def test_replay_source_plays_a_session_file(tmp_path):
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.savez(tmp_path / "s.npz", points=points, frame_offsets=np.array([0, 4, 4, 10]),
             timestamps=np.array([0.0, 0.1, 0.2]), empty_frames=np.int64(1))
    source = open_source(f"replay:{tmp_path / 's.npz'}")
    got = list(source.frames())
    assert [len(f.points) for f in got] == [4, 0, 6] and source.empty_frames == 1 and source.rate_hz == 10.0
    np.testing.assert_array_equal(got[2].points, points[4:])
    np.savez(tmp_path / "bad.npz", points=points)
    with pytest.raises(SourceError, match=r"missing keys \['frame_offsets'\] \(not a session file\)"):
        open_source(f"replay:{tmp_path / 'bad.npz'}")
    (tmp_path / "r.mcap").write_bytes(b"")
    with pytest.raises(SourceError, match=r"replay:.*r\.mcap: recording .*r\.mcap' is empty"):
        open_source(f"replay:{tmp_path / 'r.mcap'}")
    with pytest.raises(SourceError, match=r"expected replay:SESSION.npz or replay:RECORDING.mcap"):
        open_source(f"replay:{tmp_path / 'r.txt'}")


def test_replay_source_plays_a_recording_with_its_calibration(tmp_path):
    from formats.recording import Recorder

    class Result:  # the fields a recorder reads of tracker.FrameResult
        def __init__(self, seq, points):
            self.sensor, self.seq, self.timestamp, self.s_points = "cam", seq, 10.0 + seq / 20, points
            self.foreground = self.pose = self.calibration = None
            self.state, self.latency_ms = "uncalibrated", {}

    clouds = [np.full((3 + k, 3), k, np.float32) for k in range(4)]
    recorder = Recorder(tmp_path / "r.mcap", "cam")
    for k, c in enumerate(clouds):
        recorder.offer(Result(k, c))
    recorder.stop()
    for spec in (f"replay:{tmp_path / 'r.mcap'}", str(tmp_path / "r.mcap")):
        source = open_source(spec, paths=True)
        got = list(source.frames())
        assert [len(f.points) for f in got] == [3, 4, 5, 6] and source.calibration is None
        assert [f.timestamp for f in got] == pytest.approx([10.0, 10.05, 10.1, 10.15])


def test_one_parser_for_every_source_string():
    spec = sources.parse_source("ros:run.bag#/points")
    assert (spec.scheme.name, spec.arg, spec.text) == ("ros", "run.bag#/points", "ros:run.bag#/points")
    assert not spec.is_recording
    assert sources.parse_source("replay:take.mcap").is_recording
    assert sources.parse_source("C:/data/x.npz", paths=True).scheme.name == "replay"  # a path, not scheme "C"
    assert sources.parse_source("take.mcap", paths=True).arg == "take.mcap"
    with pytest.raises(SourceError, match="unknown scheme 'C'"):
        sources.parse_source("C:/data/x.npz")  # without paths, a path is not a SOURCE
    with pytest.raises(SourceError, match="no such session or recording, and not a SOURCE"):
        sources.parse_source("notes.txt", paths=True)
    with pytest.raises(SourceError, match=r"expected sim:CLIP.bvh"):
        sources.parse_source("sim:")
    with pytest.raises(SourceError, match="non-empty string"):
        sources.parse_source("  ")


def test_depth_to_points_hand_made():
    # 3 x 4 image, fx = fy = 2, principal point (1.5, 1): pixel (u, v) at depth d metres
    depth = np.zeros((3, 4), np.uint16)
    depth[1, 1] = 2000  # 2 m straight-ish ahead, half a pixel left of centre
    depth[0, 3] = 1000  # 1 m, up and to the right
    depth[2, 0] = 60000  # 60 m: beyond the range, dropped
    points = depth_to_points(depth, 0.001, 2.0, 2.0, 1.5, 1.0)
    # optical x = (u - ppx) / fx * z (right), y = (v - ppy) / fy * z (down); sensor x = z, y = -x, z = -y
    expected = np.array([[1.0, -0.75, 0.5], [2.0, 0.5, 0.0]], np.float32)
    np.testing.assert_allclose(points[np.argsort(points[:, 0])], expected, atol=1e-6)
    assert points.dtype == np.float32
    assert len(depth_to_points(depth, 0.001, 2.0, 2.0, 1.5, 1.0, stride=2)) == 0  # pixels (0,0),(0,2),(2,0),(2,2)
    assert stride_for(848, 480) == 3 and stride_for(320, 240) == 2 and stride_for(100, 100) == 1
    with pytest.raises(ValueError, match=r"depth image must be \(H, W\)"):
        depth_to_points(np.zeros((2, 2, 2)), 0.001, 1, 1, 0, 0)
