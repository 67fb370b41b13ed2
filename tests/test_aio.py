"""The asyncio helpers: a stream server's connections end with it, none left to the garbage
collector."""

from __future__ import annotations

import asyncio
import gc
import socket
import sys
from typing import Any

import pytest

from robotd.aio import ConnectionTasks

CLIENTS = 64


async def serve_and_close_with_clients_in_flight() -> None:
    """A server that CLIENTS connect to at once and that closes one loop step after asyncio
    accepted them."""
    connections = ConnectionTasks()
    served: list[asyncio.StreamWriter] = []

    async def serve(writer: asyncio.StreamWriter) -> None:
        served.append(writer)
        await asyncio.get_running_loop().create_future()

    server = await asyncio.start_server(
        lambda _r, w: connections.spawn(w, lambda: serve(w), "test.client"),
        "127.0.0.1",
        0,
        backlog=CLIENTS * 2,
    )
    port = server.sockets[0].getsockname()[1]
    clients = []
    for _ in range(CLIENTS):
        client = socket.socket()
        client.setblocking(False)
        client.connect_ex(("127.0.0.1", port))  # in progress: the kernel completes it
        clients.append(client)
    try:
        await asyncio.sleep(0)  # the listening socket is read: the connections are accepted
        await asyncio.sleep(0)
        await connections.close(server)
        assert len(connections) == 0
        assert all(w.is_closing() for w in served)
    finally:
        for client in clients:
            client.close()


def test_closing_a_server_with_connections_in_flight_leaks_no_socket(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # with a plain Server.close() every connection in flight was left to the garbage
    # collector on Python 3.13, found once its loop was gone (ResourceWarning: unclosed
    # transport; CI saw it in the peer tests)
    leaked: list[str] = []

    def unraisable(u: Any) -> None:
        leaked.append(str(u.exc_value))

    monkeypatch.setattr(sys, "unraisablehook", unraisable)
    for _ in range(5):
        asyncio.run(serve_and_close_with_clients_in_flight())
        gc.collect()
    assert not leaked, f"{len(leaked)} left to the garbage collector, e.g. {leaked[0]}"
