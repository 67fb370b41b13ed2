"""The station's end of the operator link to one robot (the robot's is
robotd/net/operator_plugin.py).

A :class:`RobotLink` dials the robot's operator port, answers its challenge with a hello
sealed with the operator's key (:class:`robotd.net.wire.OperatorOutbound`), waits for the
welcome that proves the robot holds the same key, and from then on hands every report,
map and scan to ``on_message`` and resolves each command's acknowledgement. A link that
drops redials with jittered exponential backoff; why each attempt ended is counted in
``ends`` (a robot that does not know our key closes the connection after our hello:
"refused").

Only the standard library, numpy and msgpack: the terminal commands import this.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import os
import random
import time
from collections.abc import Callable
from typing import Any

from robotd.net.peers import backoff_delay
from robotd.net.wire.base import SESSION_BYTES, Limits, WireError
from robotd.net.wire.framing import Envelope
from robotd.net.wire.operator_bodies import (
    Ack,
    CenterCommand,
    GoalCommand,
    OperatorCommand,
    Report,
    StopCommand,
    Subscribe,
    TeleopCommand,
)
from robotd.net.wire.sessions import OperatorOutbound
from robotd.station.config import RobotAddress, StationConfig

READ_CHUNK = 64 * 1024

MessageHandler = Callable[[str, Any, float], None]
"""``(robot, body, received)``: a Report, an OccupancyGrid or a ScanReport."""


class LinkDown(ConnectionError):
    """The robot cannot be reached (or refused us) right now."""


class RobotLink:
    """One robot's operator link, kept up by :meth:`run` until cancelled."""

    def __init__(
        self,
        cfg: StationConfig,
        robot: RobotAddress,
        key: bytes,
        *,
        maps: bool = False,
        scans: bool = False,
        on_message: MessageHandler | None = None,
    ) -> None:
        self.cfg, self.robot, self.key = cfg, robot, key
        self.name = robot.name
        self.maps, self.scans = maps, scans
        self.on_message = on_message
        self.limits = Limits()
        self.ready = asyncio.Event()
        self.report: Report | None = None
        self.report_at: float | None = None
        """When the last report arrived (station's monotonic clock)."""
        self.received_at: float | None = None
        self.ends: collections.Counter[str] = collections.Counter()
        self.last_end = ""
        self._sess: OperatorOutbound | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._seq = itertools.count(1)
        self._pending: dict[int, asyncio.Future[Ack]] = {}
        self._first_report = asyncio.Event()

    def age(self, now: float) -> float | None:
        """Seconds since the robot's last report, None if none arrived yet."""
        return None if self.report_at is None else now - self.report_at

    # --- the connection -------------------------------------------------------------------

    async def run(self) -> None:
        attempt = 0
        while True:
            try:
                await self._connect_once()
                reason = "closed"
            except WireError as exc:
                reason = exc.reason
            except TimeoutError:
                reason = "timeout"
            except LinkDown as exc:
                reason = str(exc)
            except OSError as exc:
                reason = type(exc).__name__
            self.ends[reason] += 1
            self.last_end = reason
            connected = self.ready.is_set()
            self._lost()
            attempt = 0 if connected else attempt + 1
            await asyncio.sleep(
                backoff_delay(
                    attempt, self.cfg.reconnect_min_s, self.cfg.reconnect_max_s, random.random()
                )
            )

    def _lost(self) -> None:
        self.ready.clear()
        self._sess, self._writer = None, None
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(LinkDown(f"link to {self.name} lost"))
        self._pending.clear()

    async def _connect_once(self) -> None:
        async with asyncio.timeout(self.cfg.connect_timeout_s):
            reader, writer = await asyncio.open_connection(
                self.robot.host, self.robot.port, limit=READ_CHUNK
            )
        try:
            sess = OperatorOutbound(
                self.key, self.cfg.name, self.name, os.urandom(SESSION_BYTES), self.limits
            )
            async with asyncio.timeout(self.cfg.handshake_timeout_s):
                while not sess.ready:
                    data = await reader.read(READ_CHUNK)
                    if not data:
                        raise LinkDown("refused" if self._sess is sess else "closed")
                    hello, envelopes = sess.feed(data)
                    if hello is not None:
                        writer.write(hello)
                        writer.write(sess.seal(Subscribe(0, self.maps, self.scans)))
                        await writer.drain()
                        self._sess = sess
                    self._dispatch(envelopes)
            self._writer = writer
            self.ready.set()
            while True:
                data = await reader.read(READ_CHUNK)
                if not data:
                    return
                _, envelopes = sess.feed(data)
                self._dispatch(envelopes)
        finally:
            writer.close()
            with contextlib.suppress(OSError, TimeoutError):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    def _dispatch(self, envelopes: list[Envelope]) -> None:
        now = time.monotonic()
        for env in envelopes:
            body = env.body
            self.received_at = now
            if isinstance(body, Ack):
                fut = self._pending.pop(body.seq, None)
                if fut is not None and not fut.done():
                    fut.set_result(body)
                continue
            if isinstance(body, Report):
                self.report, self.report_at = body, now
                self._first_report.set()
            if self.on_message is not None:
                self.on_message(self.name, body, now)

    # --- commands -----------------------------------------------------------------------

    async def wait_report(self) -> Report:
        """The first report (callers bound the wait)."""
        await self._first_report.wait()
        assert self.report is not None
        return self.report

    def _send(self, body: OperatorCommand) -> None:
        if self._sess is None or self._writer is None or not self.ready.is_set():
            raise LinkDown(f"no link to {self.name} ({self.last_end or 'connecting'})")
        self._writer.write(self._sess.seal(body))

    async def command(self, make: Callable[[int], OperatorCommand]) -> Ack:
        """Send the command ``make(seq)`` and wait for its acknowledgement, at most
        ``command_timeout_s`` (LinkDown or TimeoutError if none comes)."""
        async with asyncio.timeout(self.cfg.command_timeout_s):
            await self.ready.wait()
            seq = next(self._seq)
            fut: asyncio.Future[Ack] = asyncio.get_running_loop().create_future()
            self._pending[seq] = fut
            try:
                self._send(make(seq))
                return await fut
            finally:
                self._pending.pop(seq, None)

    async def center(self, x: float, y: float) -> Ack:
        return await self.command(lambda seq: CenterCommand(seq, x, y))

    async def goal(self, d: float, theta: float, speed: float | None, direction: int) -> Ack:
        return await self.command(lambda seq: GoalCommand(seq, d, theta, speed, direction))

    async def stop(self) -> Ack:
        return await self.command(StopCommand)

    def teleop(self, v: float, omega: float) -> None:
        """One teleop command, not acknowledged (the panel repeats it; the robot's deadman
        stops the base when they stop coming)."""
        self._send(TeleopCommand(next(self._seq), v, omega))
