"""The display-rate pose stream: each sensor's 20 Hz poses upsampled to 60 Hz (``tracker.upsample``).

``DisplayStreams`` is one hub subscriber for every sensor. A sensor's ``DisplayStream`` exists
while someone listens to it at 60 Hz (a ``/ws/pose/{sensor}?rate=60`` client, VMC at
``vmc_rate`` 60): it runs the sensor's ``Upsampler`` on its own thread and offers each step, a
``DisplayPose``, to its own subscribers, with the hub's rules (offers never block; one that raises
is logged and counted, never propagated).

The thread's clock. When a frame's pose arrives, the steps of the old forecast still due before the
frame's time go out first (a frame that came early), then the frame's corrected step at once; the
next steps follow every 1/60 s of the machine's clock, from the forecast, until the next frame or
(a step where the next frame is due waits up to half a step longer for it, so that arrival jitter
does not turn a frame's own step into a forecast half of the time)
until the forecast runs past ``tracker.upsample.MAX_HORIZON_S`` (then nothing, as the 20 Hz stream
sends nothing without a person). The step times are the sensor's clock on the 60 Hz grid, evenly
spaced and increasing whatever the arrival jitter; a dropped sensor frame only lengthens a
forecast.

Each step carries the wall-clock times (``time.time()``, seconds) at which its source frame reached
the server (``t_received``), its pose was ready (``t_pose``) and the step was made (``t_out``):
a client on the same clock measures pose-to-apply from them (docs/protocol.md, Latency).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from model.pose import PoseFrame
from server.hub import FrameResult, Hub, Subscriber, Subscription
from tracker.upsample import DEFAULT_METHOD, RATE_HZ, SENSOR_HZ, UpsampledPose, Upsampler, make_upsampler

log = logging.getLogger(__name__)

GRACE_STEPS = 0.5  # how long past its tick a step where a frame is due waits for that frame, in steps
RATES = (20, 60)  # what ?rate= accepts: the sensor's own (stamped, not upsampled) and the display rate


def wall_times(result: FrameResult) -> tuple[float, float]:
    """(t_received, t_pose): a result's ingest and pose-ready moments on the wall clock (s)."""
    now_wall, now_perf = time.time(), time.perf_counter()
    received = now_wall - (now_perf - result.received) if result.received else now_wall
    return received, received + result.latency_ms.get("total", 0.0) / 1e3


@dataclass(frozen=True)
class DisplayPose:
    """One step of a sensor's 60 Hz stream, as its subscribers see it."""

    sensor: str
    seq: int  # the stream's step counter (the grid index), 0 .. 2**32-1
    step: UpsampledPose
    source: FrameResult  # the frame the step was made from (its seq, timestamp, latency)
    t_received: float
    t_pose: float
    t_out: float
    upsample_ms: float  # what making this step cost
    rate_hz: float = RATE_HZ

    @property
    def pose(self) -> PoseFrame:
        return self.step.pose

    @property
    def timestamp(self) -> float:
        return self.step.time


class DisplayStream:
    """One sensor's upsampler and its clock thread; see the module docstring."""

    def __init__(self, sensor: str, upsampler: Upsampler, *, clock: Callable[[], float] = time.perf_counter) -> None:
        self.sensor = sensor
        self.upsampler = upsampler
        self.rate_hz = upsampler.rate_hz
        self._clock = clock
        self._cond = threading.Condition()
        self._inbox: FrameResult | None = None  # the newest frame not yet pushed (an older one is replaced)
        self._subs: dict[int, Subscriber] = {}
        self._snapshot: tuple[Subscriber, ...] = ()
        self._closed = False
        self._source: tuple[FrameResult, float, float] | None = None
        self._frame_period = 1.0 / SENSOR_HZ  # the last interval between frames
        self.replaced = 0  # frames replaced in the inbox before the thread took them
        self.steps = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=f"display-{sensor}", daemon=True)
        self._thread.start()

    # --- subscribers (any thread) ---------------------------------------------------------------

    def add(self, key: int, subscriber: Subscriber) -> None:
        with self._cond:
            self._subs[key] = subscriber
            self._snapshot = tuple(self._subs.values())

    def remove(self, key: int) -> int:
        with self._cond:
            self._subs.pop(key, None)
            self._snapshot = tuple(self._subs.values())
            return len(self._subs)

    def offer(self, result: FrameResult) -> None:
        """A frame from the pipeline thread: never blocks."""
        if result.pose is None:
            return
        with self._cond:
            if self._inbox is not None:
                self.replaced += 1
            self._inbox = result
            self._cond.notify()

    def close(self, timeout: float = 1.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout)

    # --- the clock thread -----------------------------------------------------------------------

    def _publish(self, step: UpsampledPose, cost_ms: float) -> None:
        assert self._source is not None
        result, t_received, t_pose = self._source
        item = DisplayPose(self.sensor, step.step % 2**32, step, result, t_received, t_pose, time.time(), cost_ms,
                           self.rate_hz)
        self.steps += 1
        for sub in self._snapshot:
            try:
                sub.offer(item)  # type: ignore[arg-type]
            except Exception:  # noqa: BLE001 - one broken output must not stop the others
                self.errors += 1
                log.exception("display %s: subscriber %r failed on step %d", self.sensor, sub, step.step)

    def _emit_next(self) -> bool:
        t0 = time.perf_counter()
        step = self.upsampler.next()
        if step is None:
            return False
        self._publish(step, (time.perf_counter() - t0) * 1e3)
        return True

    def _due_frame(self) -> bool:
        """The next step is where the next sensor frame is expected: better made from that frame."""
        up = self.upsampler
        tau, last = up.next_time(), self._source
        if tau is None or last is None:
            return False
        return tau >= last[0].timestamp + self._frame_period - up.tolerance

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        grace = GRACE_STEPS * period
        deadline: float | None = None
        waited = False  # the grace for a due frame was given
        while True:
            with self._cond:
                while not self._closed and self._inbox is None:
                    wait = None if deadline is None else deadline - self._clock()
                    if wait is not None and wait <= 0:
                        break
                    self._cond.wait(wait)
                if self._closed:
                    return
                result, self._inbox = self._inbox, None
            try:
                if result is not None:
                    assert result.pose is not None
                    t0 = time.perf_counter()
                    early = list(self.upsampler.steps_before(result.timestamp))
                    cost = (time.perf_counter() - t0) * 1e3 / max(len(early), 1)
                    for step in early:
                        self._publish(step, cost)
                    if self._source is not None:
                        gap = result.timestamp - self._source[0].timestamp
                        if 0.0 < gap < 0.2:
                            self._frame_period = gap
                    self.upsampler.push(result.timestamp, result.pose)
                    self._source = (result, *wall_times(result))
                    waited = False
                    deadline = self._clock() + period if self._emit_next() else None
                elif deadline is not None:
                    if not waited and self._due_frame():
                        waited = True
                        deadline += grace
                        continue
                    waited = False
                    if self._emit_next():
                        deadline = max(deadline + period, self._clock() - period)  # no burst after a stall
                    else:
                        deadline = None
            except Exception:  # noqa: BLE001 - a bad pose must not end the stream
                self.errors += 1
                log.exception("display %s: upsampling failed", self.sensor)
                self.upsampler.reset()
                deadline = None


class DisplayStreams:
    """Every sensor's 60 Hz stream, made on demand: a hub subscriber for all sensors."""

    def __init__(self, hub: Hub, parents: Any = None, *, method: str | None = None, rate_hz: float = RATE_HZ,
                 factory: Callable[[], Upsampler] | None = None) -> None:
        self.hub = hub
        self.rate_hz = float(rate_hz)
        self._factory = factory or (lambda: make_upsampler(method or DEFAULT_METHOD, parents, rate_hz=self.rate_hz))
        self._lock = threading.Lock()
        self._streams: dict[str, DisplayStream] = {}
        self._per_sensor: dict[int, tuple[str | None, Subscriber]] = {}
        self._ids = 0
        self._handle: Subscription | None = None

    def offer(self, result: FrameResult) -> None:
        stream = self._streams.get(result.sensor)
        if stream is None:
            if result.pose is None or not any(s is None for s, _ in self._per_sensor.values()):
                return
            stream = self._stream(result.sensor)  # an all-sensors subscriber: start this one's stream
        stream.offer(result)

    def _stream(self, sensor: str) -> DisplayStream:
        with self._lock:
            stream = self._streams.get(sensor)
            if stream is None:
                stream = self._streams[sensor] = DisplayStream(sensor, self._factory())
                for key, (want, sub) in self._per_sensor.items():
                    if want is None:
                        stream.add(key, sub)
            if self._handle is None:
                self._handle = self.hub.subscribe(None, self)
            return stream

    def subscribe(self, sensor: str | None, subscriber: Subscriber) -> int:
        """Offer ``subscriber`` the 60 Hz steps of ``sensor`` (or of every sensor); returns a key."""
        with self._lock:
            self._ids += 1
            key = self._ids
            self._per_sensor[key] = (sensor, subscriber)
            if self._handle is None:
                self._handle = self.hub.subscribe(None, self)
            targets = list(self._streams.values()) if sensor is None else []
        if sensor is not None:
            targets = [self._stream(sensor)]
        for stream in targets:
            stream.add(key, subscriber)
        return key

    def unsubscribe(self, key: int) -> None:
        """Remove a subscriber; a sensor's stream with nobody left stops its thread."""
        with self._lock:
            self._per_sensor.pop(key, None)
            idle = [name for name, s in self._streams.items() if s.remove(key) == 0]
            stopped = [self._streams.pop(name) for name in idle]
            if not self._per_sensor and self._handle is not None:
                self.hub.unsubscribe(self._handle)
                self._handle = None
        for stream in stopped:
            stream.close()

    def stream(self, sensor: str) -> DisplayStream | None:
        return self._streams.get(sensor)

    def close(self) -> None:
        with self._lock:
            streams = list(self._streams.values())
            self._streams.clear()
            self._per_sensor.clear()
            if self._handle is not None:
                self.hub.unsubscribe(self._handle)
                self._handle = None
        for stream in streams:
            stream.close()
