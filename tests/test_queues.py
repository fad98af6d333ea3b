"""formats.queues: the bounded drop-oldest queue, its counters and its asyncio bridge (counted, not timed)."""

from __future__ import annotations

import asyncio
import threading

import pytest

from formats.queues import AsyncDropQueue, DropQueue


def test_put_drops_the_oldest_and_counts_it():
    drops = []
    q = DropQueue(2, on_drop=lambda: drops.append(1))
    assert [q.put(i) for i in range(5)] == [False, False, True, True, True]
    assert (q.offered, q.dropped, len(drops), len(q)) == (5, 3, 3, 2)
    assert q.drain() == [3, 4] and q.get(timeout=0) is None


def test_get_waits_for_an_item_and_close_wakes_it():
    q: DropQueue[int] = DropQueue(1)
    got = []
    consumer = threading.Thread(target=lambda: got.extend([q.get(), q.get()]))
    consumer.start()
    q.put(7)
    q.close()  # the consumer takes what is left, then None
    consumer.join(5)
    assert not consumer.is_alive() and got == [7, None]
    assert q.put(8) is False and q.offered == 1  # closed: ignored


def test_drain_returns_what_is_left_after_close():
    q = DropQueue(10)
    for i in range(3):
        q.put(i)
    q.close()
    assert q.drain(timeout=5) == [0, 1, 2] and q.drain(timeout=5) == []


def test_bad_size():
    with pytest.raises(ValueError, match="maxsize"):
        DropQueue(0)


def test_async_bridge_from_another_thread():
    async def main():
        q: AsyncDropQueue[int] = AsyncDropQueue(asyncio.get_running_loop(), 3)
        producer = threading.Thread(target=lambda: [q.put(i) for i in range(10)] and None)
        producer.start()
        producer.join(5)
        got = [await q.get_async() for _ in range(3)]
        q.close()
        return got, await q.get_async(), q.dropped

    got, after_close, dropped = asyncio.run(main())
    assert got == [7, 8, 9] and after_close is None and dropped == 7


def test_clear_counts_what_it_discards_and_drained_waits_for_the_last_item():
    q: DropQueue[int] = DropQueue(2)
    for k in range(5):
        q.put(k)
    assert (q.get(0), q.dropped) == (3, 3)
    q.put(5)
    assert q.clear() == 2 and q.dropped == 5 and len(q) == 0
    q.put(6)
    q.close()
    assert not q.drained  # closed, one item left
    assert q.get(0) == 6 and q.drained and q.get(0) is None
