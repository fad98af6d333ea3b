"""``ros:BAG``: bags written by ``rosbags`` itself (ROS 1, ROS 2 sqlite3, ROS 2 MCAP), two PointCloud2
layouts built byte by byte here (not by the reader's own writer), decode to the points that went in."""

from __future__ import annotations

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags", reason="rosbags is not installed (pip install -e '.[ros]' or '.[test]')")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from formats.sources import SourceError  # noqa: E402
from sensors import open_source  # noqa: E402
from sensors.ros import decode_pointcloud2, write_bag  # noqa: E402

MSGTYPE = "sensor_msgs/msg/PointCloud2"
FLOAT32, FLOAT64, UINT16, UINT32 = 7, 8, 4, 6


def _frames(n_frames=4, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-5, 5, size=(int(rng.integers(3, 40)), 3)).astype(np.float32) for _ in range(n_frames)]


def _cloud(typestore, layout: str, points: np.ndarray, t: float, frame_id="os_lidar"):
    """A PointCloud2 of ``points`` in one of two layouts, packed here with explicit offsets.

    xyzi32: PCL's PointXYZI: x y z float32 at 0, 4, 8, 4 bytes padding, intensity float32 at 16,
            12 bytes padding (point_step 32), one row (height 1), little-endian, dense.
    ouster64: x y z float64 at 8, 16, 24 after a uint32 t at 0 (4 bytes padding), ring uint16 at 32,
              point_step 40, organized as 2 rows with 16 bytes of row padding and NaN for the beams
              without a return (is_dense False).
    """
    T = typestore.types
    Field = T["sensor_msgs/msg/PointField"]
    n = len(points)
    if layout == "xyzi32":
        step, height, width, pad = 32, 1, n, 0
        fields = [Field(name="x", offset=0, datatype=FLOAT32, count=1), Field(name="y", offset=4, datatype=FLOAT32,
                  count=1), Field(name="z", offset=8, datatype=FLOAT32, count=1),
                  Field(name="intensity", offset=16, datatype=FLOAT32, count=1)]
        cells = points
    else:
        step, height, pad = 40, 2, 16
        width = (n + 2) // 2 + 1  # room for at least two empty beams
        cells = np.full((height * width, 3), np.nan, np.float64)
        slots = np.random.default_rng(n).permutation(height * width)[:n]
        slots.sort()
        cells[slots] = points
        fields = [Field(name="t", offset=0, datatype=UINT32, count=1),
                  Field(name="x", offset=8, datatype=FLOAT64, count=1), Field(name="y", offset=16, datatype=FLOAT64,
                  count=1), Field(name="z", offset=24, datatype=FLOAT64, count=1),
                  Field(name="ring", offset=32, datatype=UINT16, count=1)]
    row_step = width * step + pad
    buf = bytearray(height * row_step)
    for k, p in enumerate(cells):
        r, c = divmod(k, width)
        at = r * row_step + c * step
        if layout == "xyzi32":
            buf[at:at + 12] = np.asarray(p, "<f4").tobytes()
            buf[at + 16:at + 20] = np.float32(k).tobytes()
        else:
            buf[at:at + 4] = np.uint32(k * 1000).tobytes()
            buf[at + 8:at + 32] = np.asarray(p, "<f8").tobytes()
            buf[at + 32:at + 34] = np.uint16(r).tobytes()
    sec = int(t)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
    Header = T["std_msgs/msg/Header"]
    header = Header(seq=0, stamp=stamp, frame_id=frame_id) if "seq" in Header.__dataclass_fields__ \
        else Header(stamp=stamp, frame_id=frame_id)
    return T[MSGTYPE](header=header, height=height, width=width, fields=fields, is_bigendian=False,
                      point_step=step, row_step=row_step, data=np.frombuffer(bytes(buf), np.uint8),
                      is_dense=layout == "xyzi32")


def _write(path, storage, layout, frames, stamps, *, topics=("/ouster/points",), garbage_at=None):
    if storage == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        writer, serialize = Writer1(path), ts.serialize_ros1
    else:
        ts = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer2(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer:
        conns = [writer.add_connection(t, MSGTYPE, typestore=ts) for t in topics]
        imu = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        for k, (points, t) in enumerate(zip(frames, stamps)):
            raw = serialize(_cloud(ts, layout, points, t), MSGTYPE)
            if k == garbage_at:
                raw = raw[: len(raw) // 3]  # a truncated message
            for conn in conns:
                writer.write(conn, int(t * 1e9) + 1000, raw)
            writer.write(imu, int(t * 1e9) + 2000, serialize(ts.types["sensor_msgs/msg/Imu"](
                header=_cloud(ts, "xyzi32", points[:1], t).header,
                orientation=ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9), angular_velocity=ts.types["geometry_msgs/msg/Vector3"](
                    x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                linear_acceleration=ts.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.8),
                linear_acceleration_covariance=np.zeros(9)), "sensor_msgs/msg/Imu"))
    return path


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("layout", ["xyzi32", "ouster64"])
def test_bag_decodes_to_the_points_that_went_in(tmp_path, storage, layout):
    frames = _frames()
    stamps = [1700000000.0 + 0.05 * k for k in range(len(frames))]
    path = _write(tmp_path / ("run.bag" if storage == "ros1" else "run"), storage, layout, frames, stamps)
    source = open_source(f"ros:{path}")  # the only PointCloud2 topic is picked (the IMU is not one)
    assert source.topic == "/ouster/points" and not source.live
    got = list(source.frames())
    assert len(got) == len(frames)
    for frame, points, t in zip(got, frames, stamps):
        np.testing.assert_array_equal(frame.points, points)  # float32 in, float32 (or exact float64) out
        assert frame.points.dtype == np.float32
        assert frame.timestamp == pytest.approx(t, abs=1e-6)  # header.stamp, not the bag time
    assert source.stats.frames == len(frames) and source.stats.malformed == 0
    assert source.rate_hz == pytest.approx(20.0, rel=1e-3)


def test_ros2_bag_opens_from_its_storage_file_too(tmp_path):
    frames = _frames(2)
    path = _write(tmp_path / "run", "mcap", "xyzi32", frames, [1.0, 1.05])
    source = open_source(f"ros:{path / 'run.mcap'}")
    assert [f.points.shape for f in source.frames()] == [f.shape for f in frames]


@pytest.mark.parametrize("layout", ["xyzi32", "ouster64"])
def test_an_mcap_file_on_its_own(tmp_path, layout):
    frames = _frames(3, seed=5)
    stamps = [20.0, 20.05, 20.1]
    path = _write(tmp_path / "run", "mcap", layout, frames, stamps)
    (path / "metadata.yaml").unlink()  # as Foxglove and other tools write MCAP: no rosbag2 folder
    lone = (path / "run.mcap").rename(tmp_path / "take.mcap")
    source = open_source(f"ros:{lone}")
    got = list(source.frames())
    assert source.topic == "/ouster/points" and source.rate_hz == pytest.approx(20.0, rel=1e-3)
    assert all(np.array_equal(f.points, p) for f, p in zip(got, frames)) and len(got) == 3
    assert [f.timestamp for f in got] == pytest.approx(stamps)


def test_a_truncated_message_is_counted_and_skipped(tmp_path):
    frames = _frames(5)
    stamps = [10.0 + 0.05 * k for k in range(5)]
    path = _write(tmp_path / "bad.bag", "ros1", "xyzi32", frames, stamps, garbage_at=2)
    source = open_source(f"ros:{path}")
    got = list(source.frames())
    assert [f.timestamp for f in got] == pytest.approx([stamps[k] for k in (0, 1, 3, 4)])
    assert source.stats.malformed == 1 and source.stats.packets == 5
    assert "message at" in source.stats.notes[0]


def test_topic_choice(tmp_path):
    frames = _frames(2)
    path = _write(tmp_path / "two", "sqlite3", "xyzi32", frames, [1.0, 1.05], topics=("/front", "/back"))
    with pytest.raises(SourceError, match=r"2 sensor_msgs/PointCloud2 topics.*ros:BAG#TOPIC.*/back"):
        open_source(f"ros:{path}")
    assert open_source(f"ros:{path}#/back").topic == "/back"
    assert len(list(open_source(f"ros:{path}#/front").frames())) == 2
    with pytest.raises(SourceError, match=r"'/imu' is not a PointCloud2 topic"):
        open_source(f"ros:{path}#/imu")
    with pytest.raises(SourceError, match="no such bag"):
        open_source(f"ros:{tmp_path / 'absent.bag'}")


def test_decode_rejects_a_layout_that_does_not_fit():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msg = _cloud(ts, "xyzi32", _frames(1)[0], 1.0)
    short = type(msg)(**{**msg.__dict__, "data": msg.data[:-5]})
    with pytest.raises(ValueError, match="data holds"):
        decode_pointcloud2(short)
    no_z = type(msg)(**{**msg.__dict__, "fields": msg.fields[:2]})
    with pytest.raises(ValueError, match="no field 'z'"):
        decode_pointcloud2(no_z)
    past = type(msg)(**{**msg.__dict__, "point_step": 10, "row_step": 10 * msg.width})
    with pytest.raises(ValueError, match="does not fit in point_step 10"):
        decode_pointcloud2(past)


def test_big_endian_and_optical_frame():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    points = np.array([[0.5, -0.25, 2.0], [1.0, 1.0, 3.0]], np.float32)  # optical: x right, y down, z forward
    msg = _cloud(ts, "xyzi32", points, 1.0, frame_id="camera_depth_optical_frame")
    data = np.frombuffer(msg.data.tobytes(), "<f4").astype(">f4").view(np.uint8)
    swapped = type(msg)(**{**msg.__dict__, "data": data, "is_bigendian": True})
    got, stamp = decode_pointcloud2(swapped)
    np.testing.assert_array_equal(got, [[2.0, -0.5, 0.25], [3.0, -1.0, -1.0]])  # x forward, y left, z up
    assert stamp == 1.0


def test_write_bag_round_trip_all_storages(tmp_path):
    frames, stamps = _frames(3, seed=4), [5.0, 5.05, 5.1]
    for name, storage in (("a.bag", None), ("b", "sqlite3"), ("c", "mcap")):
        path = write_bag(tmp_path / name, frames, stamps, storage=storage)
        got = list(open_source(f"ros:{path}").frames())
        assert all(np.array_equal(f.points, p) for f, p in zip(got, frames))
        assert [f.timestamp for f in got] == pytest.approx(stamps)
