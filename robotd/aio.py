"""Small asyncio helpers shared by the plugins, the simulator, the benches and the tests."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any


async def cancel_and_wait(*tasks: asyncio.Task[Any]) -> None:
    """Cancel each task and wait for it to finish, one after the other in the given order
    (callers rely on it to stop controllers before the drivers they command)."""
    for task in tasks:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
