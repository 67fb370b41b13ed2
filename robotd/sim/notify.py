"""Let tests and launchers await a condition on an emulator's state instead of polling."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


class Changes:
    """Call :meth:`notify` after a state change; :meth:`wait_until` wakes on each one."""

    def __init__(self) -> None:
        self._waiters: list[asyncio.Future[None]] = []

    def notify(self) -> None:
        waiters, self._waiters = self._waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    async def wait_until(self, predicate: Callable[[], bool]) -> None:
        while not predicate():
            fut = asyncio.get_running_loop().create_future()
            self._waiters.append(fut)
            await fut
