"""Shared helpers of the driver tests: running tasks, awaiting device events, line noise."""

from __future__ import annotations

import asyncio
import contextlib
import random
from collections.abc import AsyncIterator, Coroutine
from typing import Any

from robotd.aio import cancel_and_wait
from robotd.bus import Subscription
from robotd.messages import DeviceStatus

WAIT_S = 10.0
"""Generous: the machine is shared; this only bounds a test that would otherwise hang."""


@contextlib.asynccontextmanager
async def running(*coros: Coroutine[Any, Any, None]) -> AsyncIterator[list[asyncio.Task[None]]]:
    """Run coroutines as tasks; on exit cancel them last-first (drivers before emulators)
    and re-raise anything one of them died of (a crashed driver fails the test)."""
    tasks = [asyncio.create_task(c, name=f"test-task-{i}") for i, c in enumerate(coros)]
    try:
        yield tasks
    finally:
        await cancel_and_wait(*reversed(tasks))


async def device_event(sub: Subscription[DeviceStatus], device: str, up: bool) -> DeviceStatus:
    async with asyncio.timeout(WAIT_S):
        while True:
            ev = await sub.get()
            if ev.device == device and ev.up == up:
                return ev


class LineNoise:
    """Damages some of the chunks written through a pty, the ways a bad cable would.

    Each call is one write (an emulator burst or packet); with probability ``rate`` one
    fault is injected: random garbage inserted, the tail truncated, one bit flipped, or
    the last byte (a checksum, for a Kobuki packet) altered.
    """

    KINDS = ("garbage", "truncate", "flip", "checksum")

    def __init__(self, seed: int, rate: float, kinds: tuple[str, ...] = KINDS) -> None:
        self.rng = random.Random(seed)
        self.rate = rate
        self.kinds = kinds
        self.enabled = True
        self.faults = 0
        self.by_kind: dict[str, int] = dict.fromkeys(kinds, 0)

    def __call__(self, data: bytes) -> bytes:
        if not self.enabled or not data or self.rng.random() >= self.rate:
            return data
        kind = self.rng.choice(self.kinds)
        self.faults += 1
        self.by_kind[kind] += 1
        buf = bytearray(data)
        at = self.rng.randrange(len(buf))
        if kind == "garbage":
            buf[at:at] = self.rng.randbytes(self.rng.randint(1, 16))
        elif kind == "truncate":
            del buf[max(1, at) :]
        elif kind == "flip":
            buf[at] ^= 1 << self.rng.randrange(8)
        else:
            buf[-1] ^= self.rng.randint(1, 255)
        return bytes(buf)
