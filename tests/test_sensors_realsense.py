"""``realsense:FILE``: a recording written by the vendor's own library (``pyrealsense2.software_device``
and ``recorder``: the depth frames a camera would give, with its intrinsics and depth units) plays
back to the points of each depth image, in the sensor frame, and agrees with the SDK's deprojection."""

from __future__ import annotations

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not installed (pip install -e '.[realsense]')")

from sensors import open_source  # noqa: E402
from sensors.realsense import depth_to_points  # noqa: E402

W, H, FPS = 64, 48, 30
FX, FY, PPX, PPY = 50.0, 52.0, 31.5, 23.5


def _record(path, n_frames=5):
    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, FX, FY, PPX, PPY
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = rs.stream.depth, 0, 0
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = W, H, FPS, 2, rs.format.z16
    stream.intrinsics = intr
    profile = sensor.add_video_stream(stream)
    sensor.add_read_only_option(rs.option.depth_units, 0.001)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(10)
    sensor.open(profile)
    sensor.start(queue)
    rng = np.random.default_rng(0)
    images = []
    for i in range(n_frames):
        image = rng.integers(0, 6000, size=(H, W)).astype(np.uint16)  # mm; 0 = no depth, > 8 m dropped
        image[i, :] = 0
        images.append(image)
        frame = rs.software_video_frame()
        frame.pixels, frame.stride, frame.bpp = image.tobytes(), W * 2, 2
        frame.timestamp, frame.domain, frame.frame_number = 1000.0 + 33.0 * i, rs.timestamp_domain.hardware_clock, i
        frame.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(frame)
        queue.wait_for_frame(1000)
    sensor.stop()
    sensor.close()
    del recorder  # closes the file
    return images, intr


def test_a_vendor_written_recording_plays_back_to_its_points(tmp_path):
    path = tmp_path / "take.db3"  # what pyrealsense2 2.57+ records (.bag before)
    images, intr = _record(path)
    source = open_source(f"realsense:{path}")
    assert not source.live and source.rate_hz == FPS and source.stride == 1
    frames = list(source.frames())
    assert len(frames) == len(images) and source.stats.malformed == 0
    assert [f.timestamp for f in frames] == pytest.approx([1.0 + 0.033 * i for i in range(len(images))])
    scale = source.depth_scale
    assert scale == pytest.approx(0.001)
    for frame, image in zip(frames, images):
        np.testing.assert_array_equal(frame.points, depth_to_points(image, scale, FX, FY, PPX, PPY))
        assert len(frame.points) == np.count_nonzero(image)  # every pixel with depth (all within 8 m)
    # the SDK's own deprojection (optical frame: x right, y down, z forward) of a few pixels
    image = images[0]
    v, u = np.nonzero(image)
    pick = np.random.default_rng(1).choice(len(u), 20, replace=False)
    rows = np.cumsum(image.reshape(-1) > 0) - 1  # where pixel k lands among the points
    for k in pick:
        depth_m = float(image[v[k], u[k]]) * scale
        x_r, y_d, z = rs.rs2_deproject_pixel_to_point(intr, [float(u[k]), float(v[k])], depth_m)
        np.testing.assert_allclose(frames[0].points[rows[v[k] * W + u[k]]], [z, -x_r, -y_d], atol=1e-5)
