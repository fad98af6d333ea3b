"""``sim:CLIP.bvh``: the virtual LiDAR (``sim.live.VirtualLidar``) as a source.

It plays the clip after ``empty_frames`` frames of the empty room (one second, so a server or an
offline run can calibrate ground and background from them), in a loop unless ``loop=False``.
Timestamps are frame index / rate, the stream's own time; a sender paces them.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats

EMPTY_FRAMES = 20  # one second of empty room before the clip


class VirtualSource:
    live = False

    def __init__(self, clip: str | Path, name: str | None = None, *, loop: bool = True,
                 empty_frames: int = EMPTY_FRAMES, seed: int = 0) -> None:
        self.name = name or f"sim:{clip}"
        if not Path(clip).is_file():
            raise SourceError(f"{self.name}: no such BVH file {str(clip)!r}")
        try:
            from sim.live import VirtualLidar

            self.lidar = VirtualLidar(clip, seed=seed, empty_frames=empty_frames, loop=loop)
        except (OSError, ValueError) as e:
            raise SourceError(f"{self.name}: cannot play it ({e})") from None
        self.empty_frames = int(empty_frames)
        self.profile = self.lidar.rig.profile.name  # what movin send tells the server (?profile=)
        self.rate_hz = float(self.lidar.rate_hz)
        self.stats = SourceStats()
        self._closed = False

    @property
    def n_frames(self) -> int | None:
        """Frames in one pass (None when it loops)."""
        return self.lidar.n_frames

    def play_once(self) -> None:
        """Play the empty room and the clip once, then end (before ``frames()``; ``movin infer``)."""
        self.lidar.loop = False

    def frames(self) -> Iterator[SensorFrame]:
        for timestamp, points in self.lidar.frames():
            if self._closed:
                return
            self.stats.packets += 1
            self.stats.frames += 1
            yield SensorFrame(points, float(timestamp))

    def close(self) -> None:
        self._closed = True


def open(arg: str, name: str) -> VirtualSource:  # noqa: A001 - the registry's entry point
    if not arg:
        raise SourceError(f"{name!r}: expected sim:CLIP.bvh")
    return VirtualSource(arg, name)
