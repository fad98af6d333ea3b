"""Test doubles and scenes for the server tests (imported by tests/test_server_*.py).

``FakeEstimator`` stands in for ``model.runtime.PoseEstimator`` in tests only (a
``tracker.Estimator``): it returns ``model.pose.PoseFrame``s whose root follows the centroid of the
sampled points, so tests can
check that the stream carries what the pipeline computed. ``scene()`` renders a furnished room with
``calibration.synthetic`` (the real segmenter runs on it).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from model.pose import PoseFrame
from model.skeleton import bandai_skeleton


class FakeEstimator:
    def __init__(self, delay_s: float = 0.0) -> None:
        self.skeleton = bandai_skeleton()
        self.delay_s = delay_s
        self.resets = 0
        self.steps = 0
        self.threads: set[str] = set()

    def reset(self) -> None:
        self.resets += 1

    def step(self, sampled: np.ndarray, valid: np.ndarray) -> PoseFrame:
        self.threads.add(threading.current_thread().name)
        if self.delay_s:
            time.sleep(self.delay_s)
        self.steps += 1
        J = self.skeleton.n_joints
        root = sampled[valid].mean(axis=0) if valid.any() else np.zeros(3)
        rotations = np.tile([0.0, 0.0, 0.0, 1.0], (J, 1))
        return PoseFrame(root_position=root, rotations=rotations, offsets=self.skeleton.offsets.copy(),
                        contacts=np.array([1.0, 0.0]), positions=np.tile(root, (J, 1)))


def fake_factory(delay_s: float = 0.0):
    made: list[FakeEstimator] = []

    def factory():
        est = FakeEstimator(delay_s)
        made.append(est)
        return est, None

    factory.made = made
    return factory


@dataclass(frozen=True)
class Scene:
    empty: list  # (N, 3) frames of the empty room
    people: list  # (N, 3) frames with a walking person
    T_world_sensor: np.ndarray


@lru_cache(maxsize=1)
def scene(n_empty: int = 12, n_people: int = 40) -> Scene:
    from calibration import synthetic
    from model.sensor import SensorSpec

    rng = np.random.default_rng(0)
    spec = SensorSpec()
    room = synthetic.Room(furniture=(synthetic.Box((1.2, 0.0, 2.6), (2.4, 0.75, 3.6)),))
    T = synthetic.sensor_transform(1.3, np.deg2rad(-6.0), np.deg2rad(1.5))
    empty = [synthetic.render(spec, T, room, rng=rng)[0] for _ in range(n_empty)]
    people = []
    for i in range(n_people):
        body = synthetic.person(0.3 * np.sin(i / 6), 3.0 + 0.5 * np.cos(i / 9), phase=i * 0.4)
        people.append(synthetic.render(spec, T, room, [body], rng=rng)[0])
    return Scene(empty, people, T)


def wait_until(predicate, timeout: float = 10.0, step: float = 0.02) -> bool:
    """Poll ``predicate`` until it holds (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return False


def sensor_info(srv, sensor: str) -> dict | None:
    """``GET /api/sensors/{sensor}`` of a running server, or None when it has no such sensor."""
    import httpx

    r = httpx.get(f"{srv.url}/api/sensors/{sensor}")
    return r.json() if r.status_code == 200 else None


class Feeder:
    """Sends frames (looped, binary, stamped now) to an open ingest socket on a thread until
    ``stop()``: a sensor streaming at ``hz``."""

    def __init__(self, ws, frames, hz: float = 20.0):
        self.ws, self.frames, self.hz, self.sent = ws, frames, hz, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed

        from formats.protocol import encode_lidar_frame

        while not self._stop.is_set():
            try:
                self.ws.send(encode_lidar_frame(time.time(), self.frames[self.sent % len(self.frames)]))
            except ConnectionClosed:
                return
            self.sent += 1
            self._stop.wait(1.0 / self.hz)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
