"""A Foxglove WebSocket client written from the protocol (Foxglove WebSocket protocol v1:
``serverInfo``/``advertise``/``status`` JSON ops from the server, binary ``messageData``;
``subscribe``/``advertise`` JSON ops and binary ``clientMessageData`` from the client), as
Foxglove and Lichtblick speak it: the tests' operator, not the SDK talking to itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import struct
from collections.abc import Callable
from typing import Any

import websockets

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
"""What Lichtblick offers (FoxgloveWebSocketPlayer); the SDK server picks its own."""
MESSAGE_DATA = 0x01
CLIENT_MESSAGE_DATA = 0x01


class FoxgloveClient:
    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}
        """Server channels by topic."""
        self.statuses: list[dict[str, Any]] = []
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        """Per subscribed topic: (log time ns, payload)."""
        self.changed = asyncio.Event()
        self._subs: dict[int, str] = {}
        self._next_sub = 1
        self._next_chan = 1
        self._reader: asyncio.Task[None] | None = None

    @classmethod
    async def connect(cls, url: str) -> FoxgloveClient:
        ws = await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=2**26)  # type: ignore[arg-type]
        client = cls(ws)
        first = json.loads(await ws.recv())
        assert first["op"] == "serverInfo", first
        client.info = first
        client._reader = asyncio.create_task(client._read(), name="foxglove-client")
        return client

    async def close(self) -> None:
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
        await self.ws.close()

    async def _read(self) -> None:
        with contextlib.suppress(websockets.ConnectionClosed):
            async for raw in self.ws:
                if isinstance(raw, bytes):
                    if raw[0] == MESSAGE_DATA:
                        sub, log_time = struct.unpack_from("<IQ", raw, 1)
                        topic = self._subs.get(sub)
                        if topic is not None:
                            self.messages.setdefault(topic, []).append((log_time, raw[13:]))
                else:
                    msg = json.loads(raw)
                    if msg["op"] == "advertise":
                        for ch in msg["channels"]:
                            self.channels[ch["topic"]] = ch
                    elif msg["op"] == "unadvertise":
                        gone = set(msg["channelIds"])
                        self.channels = {
                            t: c for t, c in self.channels.items() if c["id"] not in gone
                        }
                    elif msg["op"] == "status":
                        self.statuses.append(msg)
                self.changed.set()

    async def until(self, pred: Callable[[], Any]) -> Any:
        """Wait until ``pred()`` is truthy (re-checked on every message); returns it."""
        while not (value := pred()):
            self.changed.clear()
            await self.changed.wait()
        return value

    async def subscribe(self, topic: str) -> None:
        ch = await self.until(lambda: self.channels.get(topic))
        sub = self._next_sub
        self._next_sub += 1
        self._subs[sub] = topic
        op = {"op": "subscribe", "subscriptions": [{"id": sub, "channelId": ch["id"]}]}
        await self.ws.send(json.dumps(op))

    async def subscribe_all(self) -> None:
        """Subscribe to every channel advertised so far (as a layout's panels would)."""
        for topic in list(self.channels):
            if topic not in self._subs.values():
                await self.subscribe(topic)

    async def advertise(self, topic: str, schema_name: str) -> int:
        chan = self._next_chan
        self._next_chan += 1
        channel = {"id": chan, "topic": topic, "encoding": "json", "schemaName": schema_name}
        await self.ws.send(json.dumps({"op": "advertise", "channels": [channel]}))
        return chan

    async def publish(self, channel: int, message: Any) -> None:
        payload = json.dumps(message).encode()
        await self.ws.send(struct.pack("<BI", CLIENT_MESSAGE_DATA, channel) + payload)

    def latest(self, topic: str) -> Any:
        """The last JSON message on a subscribed topic, decoded (None before the first)."""
        got = self.messages.get(topic)
        return json.loads(got[-1][1]) if got else None

    def status_text(self) -> str:
        return "\n".join(s["message"] for s in self.statuses)
