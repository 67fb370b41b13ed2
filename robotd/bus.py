"""The in-process message bus: typed topics, publishing that never blocks.

Each subscriber picks its own delivery policy:

* ``latest``: it only ever sees the newest message (a controller wants the current pose,
  not a backlog); superseded messages are counted in ``overwritten``.
* ``queue``: a bounded FIFO; when full the *oldest* message is dropped and counted in
  ``drops`` (a slow consumer loses history, never blocks the producer).

The bus belongs to one event loop and is not thread-safe: worker threads hand results back
to a coroutine, which publishes.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar, cast

T = TypeVar("T")

Mode = Literal["latest", "queue"]


@dataclass(frozen=True, slots=True)
class Topic(Generic[T]):
    """A named channel carrying messages of one type."""

    name: str
    type: type[T]

    def __repr__(self) -> str:
        return f"Topic({self.name!r}, {self.type.__name__})"


class Subscription(Generic[T]):
    """One subscriber's view of a topic."""

    def __init__(self, bus: Bus, topic: Topic[T], mode: Mode, maxsize: int, name: str) -> None:
        if maxsize < 1:
            raise ValueError("maxsize must be at least 1")
        self.topic = topic
        self.mode: Mode = mode
        self.name = name
        self.maxsize = 1 if mode == "latest" else maxsize
        self.drops = 0
        self.overwritten = 0
        self.received = 0
        self._bus = bus
        self._items: collections.deque[T] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._wakers: list[asyncio.Event] = []
        self._closed = False

    def _deliver(self, msg: T) -> None:
        if len(self._items) >= self.maxsize:
            self._items.popleft()
            if self.mode == "latest":
                self.overwritten += 1
            else:
                self.drops += 1
        self._items.append(msg)
        self.received += 1
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)
        for event in self._wakers:
            event.set()

    def pending(self) -> int:
        return len(self._items)

    def get_nowait(self) -> T | None:
        """The next message if one is waiting, else None."""
        return self._items.popleft() if self._items else None

    async def get(self) -> T:
        """Wait for the next message (for ``latest``: the newest one not yet seen)."""
        while not self._items:
            if self._closed:
                raise SubscriptionClosed(self.topic.name)
            loop = asyncio.get_running_loop()
            self._waiter = loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._bus._remove(self)
        for event in self._wakers:
            event.set()
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    def __aiter__(self) -> AsyncIterator[T]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[T]:
        while True:
            try:
                yield await self.get()
            except SubscriptionClosed:
                return

    def __enter__(self) -> Subscription[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


async def select(*subs: Subscription[Any]) -> AsyncIterator[tuple[Subscription[Any], Any]]:
    """Wait on several subscriptions at once, yielding ``(subscription, message)`` pairs.

    Subscriptions are served round-robin so a busy topic cannot starve a quiet one.
    """
    event = asyncio.Event()
    for sub in subs:
        sub._wakers.append(event)
    try:
        start = 0
        while True:
            for i in range(len(subs)):
                sub = subs[(start + i) % len(subs)]
                msg = sub.get_nowait()
                if msg is not None:
                    start = (start + i + 1) % len(subs)
                    yield sub, msg
                    break
            else:
                if all(s._closed for s in subs):
                    return
                event.clear()
                await event.wait()
    finally:
        for sub in subs:
            sub._wakers.remove(event)


class SubscriptionClosed(Exception):
    """Raised by ``get`` on a closed subscription."""


@dataclass(slots=True)
class TopicStats:
    published: int = 0


class Bus:
    def __init__(self) -> None:
        self._subs: dict[str, list[Subscription[Any]]] = collections.defaultdict(list)
        self._latest: dict[str, Any] = {}
        self._types: dict[str, type[Any]] = {}
        self.stats: dict[str, TopicStats] = collections.defaultdict(TopicStats)

    def _check(self, topic: Topic[Any]) -> None:
        known = self._types.setdefault(topic.name, topic.type)
        if known is not topic.type:
            raise TypeError(
                f"topic {topic.name!r} carries {known.__name__}, not {topic.type.__name__}"
            )

    def publish(self, topic: Topic[T], msg: T) -> None:
        """Deliver ``msg`` to every subscriber now; never waits."""
        self._check(topic)
        if not isinstance(msg, topic.type):
            raise TypeError(f"{topic.name}: expected {topic.type.__name__}, got {type(msg)!r}")
        self._latest[topic.name] = msg
        self.stats[topic.name].published += 1
        for sub in tuple(self._subs.get(topic.name, ())):
            sub._deliver(msg)

    def latest(self, topic: Topic[T]) -> T | None:
        """The last message published on ``topic``, if any (no subscription needed)."""
        self._check(topic)
        return cast("T | None", self._latest.get(topic.name))

    def subscribe(
        self,
        topic: Topic[T],
        mode: Mode = "queue",
        maxsize: int = 64,
        *,
        name: str = "",
        replay_latest: bool = False,
    ) -> Subscription[T]:
        """Subscribe to ``topic``. With ``replay_latest``, the last message published before
        the call is delivered first (a late joiner gets the current map at once)."""
        self._check(topic)
        sub = Subscription(self, topic, mode, maxsize, name)
        self._subs[topic.name].append(sub)
        if replay_latest and topic.name in self._latest:
            sub._deliver(self._latest[topic.name])
        return sub

    def _remove(self, sub: Subscription[Any]) -> None:
        subs = self._subs.get(sub.topic.name)
        if subs and sub in subs:
            subs.remove(sub)

    def subscriptions(self) -> list[Subscription[Any]]:
        return [s for subs in self._subs.values() for s in subs]
