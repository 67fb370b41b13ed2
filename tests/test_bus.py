"""The bus: typed topics, publish never blocks, latest-only and bounded-queue subscribers."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

import pytest

from robotd.bus import Bus, SubscriptionClosed, Topic, select


@dataclass(frozen=True)
class Tick:
    n: int


@dataclass(frozen=True)
class Tock:
    n: int


TICK: Topic[Tick] = Topic("tick", Tick)
TOCK: Topic[Tock] = Topic("tock", Tock)


def test_publish_without_subscribers_keeps_latest() -> None:
    bus = Bus()
    assert bus.latest(TICK) is None
    bus.publish(TICK, Tick(1))
    bus.publish(TICK, Tick(2))
    assert bus.latest(TICK) == Tick(2)
    assert bus.stats["tick"].published == 2


def test_wrong_message_type_is_refused() -> None:
    bus = Bus()
    with pytest.raises(TypeError):
        bus.publish(TICK, Tock(1))  # type: ignore[arg-type]


def test_same_name_other_type_is_refused() -> None:
    bus = Bus()
    bus.subscribe(TICK)
    with pytest.raises(TypeError):
        bus.subscribe(Topic("tick", Tock))


def test_queue_drops_oldest_and_counts() -> None:
    bus = Bus()
    sub = bus.subscribe(TICK, "queue", maxsize=3)
    for n in range(10):
        bus.publish(TICK, Tick(n))
    assert sub.drops == 7
    assert [sub.get_nowait(), sub.get_nowait(), sub.get_nowait()] == [Tick(7), Tick(8), Tick(9)]
    assert sub.get_nowait() is None


def test_latest_only_sees_newest() -> None:
    bus = Bus()
    sub = bus.subscribe(TICK, "latest")
    for n in range(5):
        bus.publish(TICK, Tick(n))
    assert sub.pending() == 1
    assert sub.get_nowait() == Tick(4)
    assert sub.overwritten == 4
    assert sub.drops == 0


async def test_get_waits_for_publish() -> None:
    bus = Bus()
    sub = bus.subscribe(TICK)
    waiter = asyncio.create_task(sub.get())
    await asyncio.sleep(0)
    assert not waiter.done()
    bus.publish(TICK, Tick(42))
    assert await waiter == Tick(42)


async def test_slow_subscriber_never_blocks_publisher_or_others() -> None:
    bus = Bus()
    slow = bus.subscribe(TICK, "queue", maxsize=2)
    fast = bus.subscribe(TICK, "queue", maxsize=1000)
    for n in range(1000):
        bus.publish(TICK, Tick(n))  # synchronous: returns at once
    assert fast.pending() == 1000
    assert slow.pending() == 2
    assert slow.drops == 998


async def test_replay_latest_for_late_joiners() -> None:
    bus = Bus()
    bus.publish(TICK, Tick(7))
    sub = bus.subscribe(TICK, replay_latest=True)
    assert await sub.get() == Tick(7)


async def test_close_wakes_waiter_and_unsubscribes() -> None:
    bus = Bus()
    sub = bus.subscribe(TICK)
    waiter = asyncio.create_task(sub.get())
    await asyncio.sleep(0)
    sub.close()
    with pytest.raises(SubscriptionClosed):
        await waiter
    bus.publish(TICK, Tick(1))
    assert sub.pending() == 0
    assert bus.subscriptions() == []


async def test_async_iteration_ends_on_close() -> None:
    bus = Bus()
    sub = bus.subscribe(TICK)
    for n in range(3):
        bus.publish(TICK, Tick(n))
    seen = []
    async for msg in sub:
        seen.append(msg.n)
        if msg.n == 2:
            sub.close()
    assert seen == [0, 1, 2]


async def test_select_serves_topics_round_robin() -> None:
    bus = Bus()
    ticks = bus.subscribe(TICK, maxsize=100)
    tocks = bus.subscribe(TOCK, maxsize=100)
    for n in range(5):
        bus.publish(TICK, Tick(n))
    bus.publish(TOCK, Tock(0))
    got = []
    async for sub, msg in select(ticks, tocks):
        got.append((sub.topic.name, msg.n))
        if len(got) == 6:
            break
    # The quiet topic is served second, not after the busy one's backlog.
    assert got[1] == ("tock", 0)
    assert sorted(got) == sorted([("tick", n) for n in range(5)] + [("tock", 0)])


async def test_select_wakes_on_publish() -> None:
    bus = Bus()
    ticks = bus.subscribe(TICK)
    tocks = bus.subscribe(TOCK)

    async def first() -> tuple[str, int]:
        async for sub, msg in select(ticks, tocks):
            return sub.topic.name, msg.n
        raise AssertionError("select ended")

    task = asyncio.create_task(first())
    await asyncio.sleep(0)
    bus.publish(TOCK, Tock(3))
    assert await task == ("tock", 3)
