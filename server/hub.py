"""Fan-out: every processed frame goes from a session's pipeline thread to its subscribers.

The contract the outputs (pose WebSocket, points feed, VMC, recorder) code against:

- a session's worker thread calls ``Hub.publish(result)`` once per frame it processed;
- the hub calls ``offer(result)`` of every subscriber registered for that sensor (or for all
  sensors, ``sensor=None``), on the pipeline thread, in registration order;
- ``offer`` MUST NOT block: a subscriber that does slow work (network, disk) hands the result to
  its own thread or event loop and drops when it falls behind. ``AsyncQueueSubscriber`` does
  this for asyncio consumers (drop-oldest, counted);
- an exception raised by ``offer`` is logged and counted, never propagated: one broken output
  does not stop the pipeline or the other outputs.

A ``FrameResult`` (``tracker.FrameResult``) is immutable and shared by every subscriber; its arrays
must be treated as read-only (they are flagged so).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from formats.queues import AsyncDropQueue
from tracker import FrameResult

log = logging.getLogger(__name__)


class Subscriber(Protocol):
    def offer(self, result: FrameResult) -> None:
        """Take one result. Called on the pipeline thread; must not block."""
        ...


@dataclass(frozen=True)
class Subscription:
    """The handle ``Hub.subscribe`` returns; pass it to ``Hub.unsubscribe``."""

    id: int
    sensor: str | None
    subscriber: Subscriber = field(compare=False)


class Hub:
    """Thread-safe registry of subscribers; publish() is called from pipeline threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._subs: dict[int, Subscription] = {}
        self._snapshot: tuple[Subscription, ...] = ()
        self._skeleton_message: dict[str, Any] | None = None
        self.errors = 0  # offer() calls that raised

    # --- subscribers -------------------------------------------------------------------------

    def subscribe(self, sensor: str | None, subscriber: Subscriber) -> Subscription:
        """Register ``subscriber`` for one sensor's results, or every sensor's (``sensor=None``)."""
        if not callable(getattr(subscriber, "offer", None)):
            raise TypeError(f"Hub.subscribe: {subscriber!r} has no offer(result) method")
        with self._lock:
            handle = Subscription(next(self._ids), sensor, subscriber)
            self._subs[handle.id] = handle
            self._snapshot = tuple(self._subs.values())
        return handle

    def unsubscribe(self, handle: Subscription) -> None:
        """Remove a subscription; unknown or already removed handles are ignored."""
        with self._lock:
            if self._subs.pop(handle.id, None) is not None:
                self._snapshot = tuple(self._subs.values())

    def subscribers(self, sensor: str | None = None) -> int:
        """How many subscriptions would receive results of ``sensor`` (all, if None)."""
        subs = self._snapshot
        if sensor is None:
            return len(subs)
        return sum(1 for s in subs if s.sensor is None or s.sensor == sensor)

    def publish(self, result: FrameResult) -> None:
        """Offer ``result`` to every matching subscriber. Never raises because of a subscriber."""
        for sub in self._snapshot:  # an immutable snapshot: (un)subscribe during publish is safe
            if sub.sensor is not None and sub.sensor != result.sensor:
                continue
            try:
                sub.subscriber.offer(result)
            except Exception:  # noqa: BLE001 - one broken output must not stop the others
                self.errors += 1
                log.exception("hub: subscriber %r failed on %s seq %d", sub.subscriber,
                              result.sensor, result.seq)

    # --- the skeleton every pose refers to ------------------------------------------------------

    def set_skeleton_message(self, message: dict[str, Any]) -> None:
        """Set the ``{"type": "skeleton", ...}`` message (formats.protocol.skeleton_message)."""
        self._skeleton_message = message

    def skeleton_message(self) -> dict[str, Any]:
        """Joint names, parents, rest offsets, T-pose, axes: what a client needs before poses."""
        if self._skeleton_message is None:
            raise RuntimeError("hub: no skeleton message yet (the app sets it at start-up)")
        return self._skeleton_message


class AsyncQueueSubscriber:
    """Bridges the pipeline thread to one asyncio consumer with a bounded drop-oldest queue
    (``formats.queues.AsyncDropQueue``).

    ``offer`` (any thread) queues and wakes the consumer; when ``maxsize`` results are waiting,
    the oldest is discarded and ``dropped`` counts it. ``await get()`` (the loop's thread)
    returns the oldest waiting result. ``accept`` filters results before they are queued.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int = 4,
                 accept: Callable[[FrameResult], bool] | None = None,
                 on_drop: Callable[[], None] | None = None) -> None:
        if maxsize < 1:
            raise ValueError(f"AsyncQueueSubscriber: maxsize must be >= 1, got {maxsize}")
        self._queue: AsyncDropQueue[FrameResult] = AsyncDropQueue(loop, maxsize, on_drop=on_drop)
        self._accept = accept

    @property
    def offered(self) -> int:
        return self._queue.offered

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    @property
    def closed(self) -> bool:
        return self._queue.closed

    def offer(self, result: FrameResult) -> None:
        if self._queue.closed or (self._accept is not None and not self._accept(result)):
            return
        self._queue.put(result)

    async def get(self) -> FrameResult | None:
        """The oldest waiting result; None once ``close()`` was called and nothing is left."""
        return await self._queue.get_async()

    def pending(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        """Stop accepting results and wake a waiting ``get()`` (which then returns None). Any thread."""
        self._queue.close()
