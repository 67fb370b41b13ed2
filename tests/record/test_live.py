"""The live plugin: a Foxglove WebSocket server on loopback, spoken to with the stdlib.

The client does the RFC 6455 handshake and framing by hand (a few lines), then the Foxglove
protocol: the server's ``serverInfo`` and ``advertise``, a ``subscribe``, and a binary
message frame carrying the scan.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import os
import socket
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from robotd import messages as m
from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.plugins import PluginContext
from robotd.record.plugin import LivePlugin
from tests.record.support import scan

WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class WsClient:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def connect(cls, port: int) -> tuple[WsClient, dict[str, str]]:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        key = base64.b64encode(os.urandom(16)).decode()
        writer.write(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n"
                "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n"
            ).encode()
        )
        status = (await reader.readline()).decode()
        headers = {}
        while (line := (await reader.readline()).decode().strip()) != "":
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        headers["status"] = status
        accept = base64.b64encode(hashlib.sha1((key + WS_GUID).encode()).digest()).decode()
        assert headers.get("sec-websocket-accept") == accept
        return cls(reader, writer), headers

    async def frame(self) -> tuple[int, bytes]:
        b0, b1 = await self.reader.readexactly(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", await self.reader.readexactly(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", await self.reader.readexactly(8))
        assert not b1 & 0x80  # servers do not mask
        return b0 & 0x0F, await self.reader.readexactly(n)

    async def json_op(self, op: str) -> dict[str, Any]:
        while True:
            code, data = await self.frame()
            if code == 1:
                doc = json.loads(data)
                if doc.get("op") == op:
                    return dict(doc)

    def send_json(self, doc: dict[str, Any]) -> None:
        payload = json.dumps(doc).encode()
        mask = os.urandom(4)
        head = bytes([0x81])
        n = len(payload)
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.writer.write(head + mask + body)

    async def close(self) -> None:
        self.writer.close()
        await self.writer.wait_closed()


async def test_live_server_serves_scans_on_loopback(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(live={"port": free_port()})
    assert robot.live.host == "127.0.0.1"
    plugin = LivePlugin(robot)
    ctx = make_ctx(robot, "live")
    task = asyncio.create_task(plugin.run(ctx), name="live")
    async with asyncio.timeout(60):
        ready = asyncio.create_task(plugin.listening.wait())
        await asyncio.wait([ready, task], return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            task.result()  # the plugin failed: show why
        assert plugin.port == robot.live.port
        client, headers = await WsClient.connect(plugin.port)
        try:
            await _scans_come_through(ctx, client, headers)
        finally:
            await client.close()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def _scans_come_through(
    ctx: PluginContext, client: WsClient, headers: dict[str, str]
) -> None:
    """The handshake, the advertisement, then scans published every 0.1 s (the server's
    writer thread may be slow on a loaded machine) until one reaches our subscription."""
    assert " 101 " in headers["status"]
    assert headers["sec-websocket-protocol"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    info = await client.json_op("serverInfo")
    assert info["name"] == "robotd lyon"

    first = scan(0, np.random.default_rng(0))
    ctx.bus.publish(m.SCAN, first)
    advertised = await client.json_op("advertise")
    by_topic = {c["topic"]: c for c in advertised["channels"]}
    assert by_topic["/scan"]["schemaName"] == "foxglove.LaserScan"
    client.send_json(
        {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": by_topic["/scan"]["id"]}]}
    )
    # keep publishing until the subscription is in place and a scan comes through
    shown = np.where(first.valid, first.ranges, np.nan).tobytes()

    async def keep_publishing() -> None:
        while True:
            ctx.bus.publish(m.SCAN, first)
            await asyncio.sleep(0.1)

    publisher = asyncio.create_task(keep_publishing(), name="test.publisher")
    try:
        while True:
            code, data = await client.frame()
            if code == 2 and data[0] == 1:
                (sub_id,) = struct.unpack("<I", data[1:5])
                assert sub_id == 7
                assert shown in data[13:]
                break
    finally:
        await cancel_and_wait(publisher)


async def test_port_in_use_is_reported(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        robot = robot_config(live={"port": busy.getsockname()[1]})
        plugin = LivePlugin(robot)
        with pytest.raises(RuntimeError, match="Address already in use"):
            await plugin.run(make_ctx(robot, "live"))
