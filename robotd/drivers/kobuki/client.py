"""The link to the Kobuki, as kobuki_core's spin loop keeps it (docs/protocols.md §2.9).

The base talks unasked at 50 Hz. The link is *alive* while valid packets keep coming; after
``link_timeout_s`` without one it is not alive (one stop goes out, then nothing until the
base talks again), and after ``reopen_after_s`` the port is closed and reopened with backoff.
Before deciding that the base fell silent, the client reads what is already buffered: a loop
that did not run for a while (a frozen or starved process) finds the base's backlog there,
and the link was never lost. What the packets mean and what to answer is the handler's.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from robotd.drivers.kobuki.config import BaseConfig
from robotd.drivers.kobuki.protocol import STOP_FRAME, FeedbackPacket, PacketFinder, decode_feedback
from robotd.drivers.serial import Backoff, LinkStalled, PortClosed, SerialPort, open_when_present


@dataclass
class KobukiStats:
    packets: int = 0
    bad_checksum: int = 0
    bad_length: int = 0
    bytes_skipped: int = 0
    malformed_sub_payloads: int = 0
    commands_sent: int = 0
    deadman_stops: int = 0
    link_timeouts: int = 0
    backlogs: int = 0
    """Silences ended by packets already buffered (the loop, not the base, had stopped)."""
    connects: int = 0
    link_errors: int = 0


class LinkHandler(Protocol):
    def link_opened(self) -> None:
        """A session starts on a freshly opened port."""

    def link_alive(self, alive: bool, detail: str) -> None:
        """The link became alive, or stopped being alive (``detail`` says why)."""

    def feedback(self, now: float, packets: list[FeedbackPacket]) -> bytes:
        """Packets just decoded (read at ``now``); returns the frames to answer with."""
        ...

    def port_missing(self, error: OSError) -> None:
        """The port cannot be opened (said once per outage)."""


class KobukiClient:
    """Opens the base's port, keeps the link, and hands feedback to a :class:`LinkHandler`."""

    BACKOFF_MIN_S = 0.05
    TICK_S = 0.25
    """The loop wakes at least this often, so ``beat`` shows it runs."""

    def __init__(
        self,
        cfg: BaseConfig,
        stats: KobukiStats,
        handler: LinkHandler,
        beat: Callable[[], None],
        log: Any,
    ) -> None:
        self.cfg = cfg
        self.stats = stats
        self.handler = handler
        self.beat = beat
        self.log = log
        self.alive = False
        self.port: SerialPort | None = None

    def send(self, frame: bytes) -> bool:
        """Write ``frame`` now if the link is alive; False if it was not sent."""
        port = self.port
        if not self.alive or port is None or port.stream.closed:
            return False
        with contextlib.suppress(PortClosed):
            port.write(frame)
            return True
        return False

    async def run(self) -> None:
        """Connect, keep the link, reconnect; until cancelled."""
        backoff = Backoff(self.BACKOFF_MIN_S, self.cfg.reconnect_max_s, self.beat)
        announce = True

        def missing(exc: OSError) -> None:
            self.handler.port_missing(exc)
            self.log.warning("base port unavailable", port=self.cfg.port, error=str(exc))

        while True:
            self.beat()
            port = await open_when_present(
                self.cfg.port, self.cfg.baud, backoff, missing if announce else None
            )
            self.stats.connects += 1
            self.port = port
            packets_before = self.stats.packets
            try:
                self.handler.link_opened()
                await self._session(port)
            except (PortClosed, LinkStalled) as exc:
                self.stats.link_errors += 1
                self.log.warning("base link lost", error=str(exc), kind=type(exc).__name__)
            finally:
                if not port.stream.closed:
                    with contextlib.suppress(PortClosed):
                        port.write(STOP_FRAME)  # last word to the base: stop
                self.port = None
                port.close()
                if self.alive:
                    self.alive = False
                    self.handler.link_alive(False, "link lost")
            announce = False  # the loss was logged; the port's absence needs no second line
            if self.stats.packets > packets_before:
                backoff.reset()
            await backoff.wait()

    async def _session(self, port: SerialPort) -> None:
        finder = PacketFinder()
        last_valid = time.monotonic()
        while True:
            self.beat()
            limit = self.cfg.link_timeout_s if self.alive else self.cfg.reopen_after_s
            wait = last_valid + limit - time.monotonic()
            if wait <= 0:
                if self._feed(port, finder, port.read_available()):
                    self.stats.backlogs += 1
                    last_valid = time.monotonic()
                    continue
                if not self.alive:
                    raise LinkStalled(f"no valid packet for {self.cfg.reopen_after_s} s")
                # kobuki_core: not alive after link_timeout without a valid packet, and
                # then nothing is sent until the base talks again. One stop first: the
                # firmware holds the last command, and the other direction may still work.
                self.alive = False
                self.stats.link_timeouts += 1
                self.handler.link_alive(False, "no feedback")
                port.write(STOP_FRAME)
                continue
            try:
                async with asyncio.timeout(min(wait, self.TICK_S)):
                    data = await port.read()
            except TimeoutError:
                continue
            if self._feed(port, finder, data):
                last_valid = time.monotonic()

    def _feed(self, port: SerialPort, finder: PacketFinder, data: bytes) -> bool:
        """Decode ``data``, hand it over and send the answer; True if a valid packet came."""
        if not data:
            return False
        payloads = finder.feed(data)
        s = self.stats
        s.packets += finder.packets
        s.bad_checksum += finder.bad_checksum
        s.bad_length += finder.bad_length
        s.bytes_skipped += finder.bytes_skipped
        finder.packets = finder.bad_checksum = finder.bad_length = finder.bytes_skipped = 0
        packets = [decode_feedback(p) for p in payloads]
        for fb in packets:
            s.malformed_sub_payloads += fb.malformed
        valid = any(fb.core is not None for fb in packets)
        if valid and not self.alive:
            self.alive = True
            self.handler.link_alive(True, "")
        if packets:
            # One answer per read, not per packet: a backlog of hundreds of packets gets
            # the current command once.
            frames = self.handler.feedback(time.monotonic(), packets)
            if frames and self.alive:
                port.write(frames)
        return valid
