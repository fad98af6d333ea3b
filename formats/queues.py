"""The bounded drop-oldest queue between a producer that must never wait and a slower consumer.

Every hand-off off the pipeline thread uses it: a session's ingest queue (the event loop or a source
thread -> the worker), a pose client's queue (the worker -> the event loop, ``AsyncDropQueue``),
the recorder's writer and the VMC sender (a one-slot mailbox).

- ``put`` never blocks: when ``maxsize`` items wait, the oldest is discarded, counted in
  ``dropped`` and reported to ``on_drop`` (on the producer's thread, outside the lock);
- ``get`` / ``drain`` block the consumer (with a timeout); after ``close`` they return what is
  left, then ``None`` / ``[]``; ``put`` after ``close`` is ignored.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class DropQueue(Generic[T]):
    """Thread-safe bounded FIFO that drops its oldest item when full."""

    def __init__(self, maxsize: int, *, on_drop: Callable[[], None] | None = None) -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise ValueError(f"DropQueue: maxsize must be an integer >= 1, got {maxsize!r}")
        self.maxsize = maxsize
        self._items: deque[T] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._on_drop = on_drop
        self.offered = 0  # items put (dropped ones included)
        self.dropped = 0  # items discarded unread because the queue was full
        self.closed = False

    def put(self, item: T) -> bool:
        """Append ``item``; True when the oldest waiting item was dropped to make room."""
        with self._cond:
            if self.closed:
                return False
            self.offered += 1
            dropped = len(self._items) >= self.maxsize
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()
        if dropped and self._on_drop is not None:
            self._on_drop()
        self._wake()
        return dropped

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, waiting up to ``timeout`` s (None: until one comes or the queue closes);
        None on timeout or once closed and empty."""
        with self._cond:
            if not self._wait(timeout):
                return None
            return self._items.popleft()

    def drain(self, timeout: float | None = None) -> list[T]:
        """Every waiting item, oldest first, waiting up to ``timeout`` s for the first one."""
        with self._cond:
            if not self._wait(timeout):
                return []
            items = list(self._items)
            self._items.clear()
            return items

    def _wait(self, timeout: float | None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._items and not self.closed:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            self._cond.wait(left)
        return bool(self._items)

    def clear(self) -> int:
        """Discard every waiting item (counted in ``dropped``); how many there were."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            self.dropped += n
        return n

    @property
    def drained(self) -> bool:
        """Closed, and every item taken."""
        with self._cond:
            return self.closed and not self._items

    def close(self) -> None:
        """Refuse new items and wake every waiting consumer (they get what is left, then None)."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()
        self._wake()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def _wake(self) -> None:
        """Called after a put or a close, outside the lock (the asyncio bridge wakes its loop)."""


class AsyncDropQueue(DropQueue[T]):
    """A ``DropQueue`` whose consumer is an asyncio task: ``put`` from any thread, ``await get_async()``
    on the loop's thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int, *,
                 on_drop: Callable[[], None] | None = None) -> None:
        super().__init__(maxsize, on_drop=on_drop)
        self._loop = loop
        self._event = asyncio.Event()

    def _wake(self) -> None:
        try:
            self._loop.call_soon_threadsafe(self._event.set)
        except RuntimeError:  # the loop is closed: the consumer is gone
            with self._cond:
                self.closed = True

    async def get_async(self) -> T | None:
        """The oldest item; None once closed and empty."""
        while True:
            with self._cond:
                if self._items:
                    return self._items.popleft()
                if self.closed:
                    return None
            # Cleared in the same synchronous step as the empty check: a set() scheduled by a put
            # meanwhile runs only after we await, so no wake-up is lost.
            self._event.clear()
            await self._event.wait()
