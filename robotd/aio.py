"""Small asyncio helpers shared by the plugins, the simulator, the benches and the tests."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Coroutine
from typing import Any


async def cancel_and_wait(*tasks: asyncio.Task[Any]) -> None:
    """Cancel each task and wait for it to finish, one after the other in the given order
    (callers rely on it to stop controllers before the drivers they command)."""
    for task in tasks:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


class ConnectionTasks:
    """The handler tasks of a stream server's connections, owned by the plugin that serves
    them (referenced, named, cancelled when it stops), not by asyncio's stream protocol.

    Each connection's writer is closed when its task ends, even one cancelled before its
    first step (whose own cleanup never runs); a connection the server had accepted but not
    yet handed over when the plugin stopped is closed at once. Either way no socket is left
    for the garbage collector.
    """

    def __init__(self) -> None:
        self._tasks: set[asyncio.Task[None]] = set()
        self._stopped = False

    def __len__(self) -> int:
        return len(self._tasks)

    def spawn(
        self,
        writer: asyncio.StreamWriter,
        handler: Callable[[], Coroutine[Any, Any, None]],
        name: str,
    ) -> None:
        """Serve one connection with ``handler()`` in a task of its own (or close it, if
        stopped)."""
        if self._stopped:
            writer.close()
            return
        task = asyncio.get_running_loop().create_task(handler(), name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        task.add_done_callback(lambda _task: writer.close())

    async def stop(self) -> None:
        """Cancel every connection's task and wait for them; later connections are closed."""
        self._stopped = True
        for task in self._tasks:
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks)

    async def close(self, server: asyncio.Server) -> None:
        """Close ``server`` and end every connection it gave us, leaking none.

        A connection asyncio has just accepted becomes a transport one loop step later, and
        closing the server in between fails that transport's construction
        (``Server._attach`` asserts the server is open) and leaves its socket to the garbage
        collector: on Python 3.13 every connection in flight, measured. So the listening
        sockets stop being read first, one step lets those in flight become transports,
        and only then is the server closed and its connections ended."""
        loop = asyncio.get_running_loop()
        for sock in server.sockets:
            loop.remove_reader(sock.fileno())
        await asyncio.sleep(0)
        server.close()
        await self.stop()
        await server.wait_closed()
