"""``realsense:[SERIAL|FILE.bag]``: an Intel RealSense depth camera, live or recorded, via ``pyrealsense2``.

``realsense:`` opens the first camera, ``realsense:SERIAL`` the one with that serial number,
``realsense:FILE.bag`` (or ``.db3``, what SDK 2.57 and later record) a recording made by the
RealSense Viewer, ``rs-record`` or ``pyrealsense2.recorder`` (played as fast as it is read, its own
timestamps kept). Each depth frame becomes points with the stream's own
intrinsics (pinhole: ``x = (u - ppx) / fx * z``, ``y = (v - ppy) / fy * z``; the D400 depth stream
is undistorted), in metres through the device's depth scale, then turned from the camera's optical
frame (z forward, x right, y down) to the sensor frame (x forward, y left, z up). Pixels without
depth (0) or beyond ``MAX_RANGE_M`` are dropped; every ``stride``-th pixel of each row and column
is used, so a frame stays under ``MAX_POINTS`` (a 848 x 480 stream would be 407,040 points).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats, skip_malformed
from sensors.registry import require

EXTRA = "realsense"
MAX_POINTS = 50_000
MAX_RANGE_M = 8.0
WAIT_MS = 2000
RECORDING_SUFFIXES = (".bag", ".db3")  # the SDK records ROS 1 .bag files, from 2.57 on ROS 2 .db3


def stride_for(width: int, height: int, max_points: int = MAX_POINTS) -> int:
    """The smallest pixel stride that keeps a (height, width) image under ``max_points`` points."""
    return max(1, math.ceil(math.sqrt(width * height / max_points)))


def depth_to_points(depth: np.ndarray, depth_scale: float, fx: float, fy: float, ppx: float, ppy: float, *,
                    stride: int = 1, max_range: float = MAX_RANGE_M) -> np.ndarray:
    """(H, W) uint16 depth image -> (N, 3) float32 points, x forward y left z up, metres."""
    if depth.ndim != 2:
        raise ValueError(f"depth image must be (H, W), got shape {depth.shape}")
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]  # (h, w) pixel rows, columns
    z = depth[::stride, ::stride].astype(np.float32) * np.float32(depth_scale)  # (h, w) metres along the axis
    keep = (z > 0) & (z <= max_range)
    z, u, v = z[keep], u[keep].astype(np.float32), v[keep].astype(np.float32)
    x_right = (u - np.float32(ppx)) / np.float32(fx) * z
    y_down = (v - np.float32(ppy)) / np.float32(fy) * z
    return np.stack([z, -x_right, -y_down], axis=1).astype(np.float32)  # (N, 3)


class RealSenseSource:
    """A camera (through an ``rs.pipeline``) or a recording (its playback device read directly, not
    in real time, into a deep frame queue, so no frame of the file is dropped however slow the
    reader)."""

    def __init__(self, arg: str, name: str) -> None:
        self.name = name
        self.rs = rs = require("pyrealsense2", name, EXTRA)
        self.file = arg if arg.endswith(RECORDING_SUFFIXES) else None
        self.live = self.file is None
        self.stats = SourceStats()
        self.pipeline = self._sensor = self._playback = None
        if self.file is not None:
            if not Path(self.file).is_file():
                raise SourceError(f"{name}: no such recording {self.file!r}")
            try:
                device = rs.context().load_device(self.file)
                self._playback = device.as_playback()
                self._playback.set_real_time(False)  # as fast as it is read; its timestamps pace it
                self._sensor = device.first_depth_sensor()
                stream = next(p for p in self._sensor.get_stream_profiles() if p.stream_type() == rs.stream.depth)
                self._queue = rs.frame_queue(64, True)
                self._sensor.open(stream)
                self._sensor.start(self._queue)
            except (RuntimeError, StopIteration) as e:
                raise SourceError(f"{name}: cannot open recording {self.file!r}: {e or 'no depth stream'}") from None
            stream = stream.as_video_stream_profile()
        else:
            config = rs.config()
            if arg:
                config.enable_device(arg)
            config.enable_stream(rs.stream.depth)
            self.pipeline = rs.pipeline()
            try:
                profile = self.pipeline.start(config)
            except RuntimeError as e:
                what = f"camera {arg!r}" if arg else "a camera"
                raise SourceError(f"{name}: cannot open {what}: {e}") from None
            device = profile.get_device()
            stream = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        self.intrinsics = stream.get_intrinsics()
        self.rate_hz = float(stream.fps() or 30)
        self.stride = stride_for(self.intrinsics.width, self.intrinsics.height)
        self._closed = False

    def _next(self):
        """The next depth frame, None while waiting (a camera), or False at the recording's end."""
        if self.pipeline is not None:
            ok, frames = self.pipeline.try_wait_for_frames(WAIT_MS)
            return (frames.get_depth_frame() or "no depth") if ok else None
        ok, frame = self._queue.try_wait_for_frame(WAIT_MS)
        if ok:
            return frame.as_depth_frame() if frame.is_depth_frame() else "no depth"
        return False if self._playback.current_status() == self.rs.playback_status.stopped else None

    def frames(self) -> Iterator[SensorFrame]:
        i = self.intrinsics
        while not self._closed:
            depth = self._next()
            if depth is False:
                return  # the recording ended
            if depth is None:
                continue
            self.stats.packets += 1
            if isinstance(depth, str):
                skip_malformed(self.stats, "a frameset without a depth frame")
                continue
            try:
                image = np.asanyarray(depth.get_data())
                points = depth_to_points(image, self.depth_scale, i.fx, i.fy, i.ppx, i.ppy, stride=self.stride)
            except ValueError as e:
                skip_malformed(self.stats, str(e))
                continue
            self.stats.frames += 1
            yield SensorFrame(points, depth.get_timestamp() * 1e-3)  # the device's clock, ms -> s

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                if self.pipeline is not None:
                    self.pipeline.stop()
                else:
                    self._sensor.stop()
                    self._sensor.close()
            except RuntimeError:
                pass


def open(arg: str, name: str) -> RealSenseSource:  # noqa: A001 - the registry's entry point
    return RealSenseSource(arg, name)
