"""The TCP transport of the peers plugin (``net.transport: tcp``, the default; §3.2.3, Fig. 3.8).

Topology (the design decision, as in Fig. 3.8): **one TCP connection per ordered pair**.
Each robot dials every configured peer and sends on that connection only; it receives on
the connections the peers dialled to it. So a robot's data to a peer and the peer's data to
it never share a socket, a slow or dead peer costs only its own two links, and "who is
this?" is answered once per connection by the authenticated hello (:mod:`robotd.net.wire`),
not by which port it arrived on (the report used one receiving port per peer instead).

* Outbound (one task per peer): connect, read the peer's challenge, answer with our hello,
  then send cycles (:meth:`robotd.net.peers_plugin.PeersPlugin._send_cycles`; a new connection
  starts with the map). Writes have a timeout; at most one cycle is ever pending, so
  nothing queues up behind a peer that stopped reading. Failures redial with jittered
  exponential backoff.
* Inbound (one task per connection): challenge, hello, then frames. Until its hello a
  connection holds one of a few pending slots, bounded in total and per source address
  (:mod:`robotd.net.admission`), for the short handshake budget; authenticated links do
  not count, so the configured peers keep theirs whatever strangers do. Read timeouts guard
  against silence (``silence_timeout_s``), a slow handshake and a frame that trickles in
  (``frame_timeout_s``, the slow-loris guard). Any bad frame closes the connection and is
  counted under its reason; the peer redials.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import socket
import time
from typing import TYPE_CHECKING

from robotd.aio import ConnectionTasks
from robotd.net.admission import PendingSlots, source_of
from robotd.net.config import PeerAddress
from robotd.net.peers import OFFLOAD_BYTES, LinkStats, Progress, backoff_delay
from robotd.net.wire.base import NONCE_BYTES, WireError
from robotd.net.wire.sessions import InboundSession, OutboundSession
from robotd.plugins import PluginContext

if TYPE_CHECKING:
    # the plugin owns its transport, which calls back into it: for the types only
    from robotd.net.peers_plugin import PeersPlugin

READ_CHUNK = 64 * 1024
PENDING_MIN_AGE = 0.25
"""A source at its pending limit replaces its oldest connection by a new one only once that
one has had this share of the handshake budget (else the new one is refused, cheaply)."""


class TcpTransport:
    """Listens for the peers' connections and dials each configured peer."""

    def __init__(self, plugin: PeersPlugin, key: bytes) -> None:
        self.plugin, self.key, self.net = plugin, key, plugin.net
        self.peer_names = frozenset(p.name for p in self.net.peers)
        self.pending: PendingSlots[asyncio.StreamWriter] = PendingSlots(
            self.net.max_pending,
            self.net.max_pending_per_source,
            PENDING_MIN_AGE * self.net.handshake_timeout_s,
        )
        self._inbound = ConnectionTasks()

    def counters(self) -> dict[str, int]:
        return {"pending": len(self.pending)}

    async def run(self, ctx: PluginContext) -> None:
        plugin = self.plugin
        self.pending.protected = await self._peer_addresses()
        server = await asyncio.start_server(
            lambda r, w: self._spawn(ctx, r, w),
            self.net.listen_host,
            self.net.listen_port,
            limit=READ_CHUNK,
            backlog=self.net.listen_backlog,
        )
        plugin.port = int(server.sockets[0].getsockname()[1])
        plugin.listening.set()
        ctx.log.info("peers.listening", host=self.net.listen_host, port=plugin.port)
        try:
            async with asyncio.TaskGroup() as tg:
                for peer in self.net.peers:
                    tg.create_task(self._dial_loop(ctx, peer), name=f"peers.dial.{peer.name}")
        finally:
            await self._inbound.close(server)

    async def _peer_addresses(self) -> frozenset[str]:
        """The configured peers' addresses (spared by the pending slots' evictions); a name
        that does not resolve now is simply not spared."""
        loop = asyncio.get_running_loop()
        out: set[str] = set()
        for peer in self.net.peers:
            try:
                infos = await loop.getaddrinfo(peer.host, peer.port, type=socket.SOCK_STREAM)
            except OSError:
                continue
            out.update(source_of(info[4]) for info in infos)
        return frozenset(out)

    def _spawn(
        self, ctx: PluginContext, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        """A new inbound connection: it takes a pending slot (or is refused, or another
        connection is evicted for it), and its handler is one of our connection tasks."""
        peername = writer.get_extra_info("peername")
        remote, source = str(peername), source_of(peername)
        admission = self.pending.admit(source, writer, time.monotonic())
        if admission.evicted is not None:
            self.plugin._reject(ctx, "evicted", None, source, "a newer connection took its slot")
            admission.evicted.close()
        if not admission.admitted:
            self.plugin._reject(ctx, "pending_full", None, source, "no pending slot free")
            writer.close()
            return
        self._inbound.spawn(
            writer,
            lambda: self._receive(ctx, reader, writer, remote, source),
            f"peers.inbound.{remote}",
        )

    async def _receive(
        self,
        ctx: PluginContext,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        remote: str,
        source: str,
    ) -> None:
        net = self.net
        loop = asyncio.get_running_loop()
        sess = InboundSession(
            self.key,
            self.plugin.robot.name,
            self.peer_names,
            os.urandom(NONCE_BYTES),
            self.plugin.limits,
        )
        peer: str | None = None
        try:
            writer.write(sess.challenge())
            async with asyncio.timeout(net.write_timeout_s):
                await writer.drain()
            handshake_by = loop.time() + net.handshake_timeout_s
            frame_started: float | None = None
            while True:
                if peer is None:
                    deadline, why = handshake_by, "handshake_timeout"
                elif frame_started is not None:
                    deadline, why = frame_started + net.frame_timeout_s, "slow_frame"
                else:
                    deadline, why = loop.time() + net.silence_timeout_s, "silent"
                try:
                    async with asyncio.timeout_at(deadline):
                        data = await reader.read(READ_CHUNK)
                except TimeoutError:
                    self.plugin._reject(ctx, why, peer, source, "read timed out")
                    return
                if not data:
                    if sess.decoder.partial:
                        self.plugin._reject(ctx, "truncated", peer, source, "closed inside a frame")
                    return
                was_partial = sess.decoder.partial > 0
                if peer is not None:  # its bytes count before what they carry is delivered
                    self.plugin.links[peer].bytes_in += len(data)
                sess.decoder.push(data)
                completed = 0
                while (frame := sess.decoder.pop()) is not None:
                    completed += 1
                    if len(frame) > OFFLOAD_BYTES:
                        env = await ctx.in_thread(sess.open, frame)
                    else:
                        env = sess.open(frame)
                    if peer is None:
                        peer = env.sender
                        self.pending.release(writer)
                        old = self.plugin._claim(ctx, peer, writer, sess.session, remote)
                        if isinstance(old, asyncio.StreamWriter):
                            old.close()
                        self.plugin.links[peer].bytes_in += len(data)  # the hello's chunk
                    else:
                        self.plugin._deliver(ctx, peer, env.body)
                    self.plugin.links[peer].frames_in += 1
                if peer is None:
                    self.plugin.unauthenticated_bytes_in += len(data)
                if sess.decoder.partial == 0:
                    frame_started = None
                elif completed or not was_partial:
                    frame_started = loop.time()
        except WireError as exc:
            self.plugin._reject(ctx, exc.reason, peer, source, str(exc))
        except OSError as exc:
            ctx.log.debug("peers.inbound_error", peer=peer, remote=remote, error=repr(exc))
        finally:
            self.pending.release(writer)
            writer.close()
            if peer is not None:
                self.plugin._disconnected(ctx, peer, writer)

    async def _dial_loop(self, ctx: PluginContext, peer: PeerAddress) -> None:
        link = self.plugin.links[peer.name]
        attempt = 0
        while True:
            before = link.connects_out
            try:
                await self._dial_once(ctx, peer)
                reason = "closed"
            except WireError as exc:
                reason = exc.reason
                self.plugin._warn_throttled(
                    ctx, "peers.outbound_rejected", reason, peer.name, error=str(exc)
                )
            except TimeoutError:
                reason = "timeout"
            except OSError as exc:
                reason = type(exc).__name__
            link.outbound_ends[reason] += 1
            attempt = 0 if link.connects_out != before else attempt + 1
            delay = backoff_delay(
                attempt, self.net.reconnect_min_s, self.net.reconnect_max_s, random.random()
            )
            ctx.log.debug("peers.redial", peer=peer.name, reason=reason, delay_s=round(delay, 3))
            await asyncio.sleep(delay)

    async def _dial_once(self, ctx: PluginContext, peer: PeerAddress) -> None:
        link = self.plugin.links[peer.name]
        async with asyncio.timeout(self.net.connect_timeout_s):
            reader, writer = await asyncio.open_connection(peer.host, peer.port, limit=READ_CHUNK)
        try:
            sess = OutboundSession(
                self.key, self.plugin.robot.name, peer.name, self.plugin.session, self.plugin.limits
            )
            async with asyncio.timeout(self.net.handshake_timeout_s):
                hello = None
                while hello is None:
                    data = await reader.read(READ_CHUNK)
                    if not data:
                        raise ConnectionResetError("closed before its challenge")
                    link.bytes_in += len(data)
                    hello = sess.feed(data)
            await self._write(writer, [hello], link)
            link.connects_out += 1
            ctx.log.info("peers.outbound", peer=peer.name, **self.plugin._traffic(peer.name))
            await self._send_until_closed(ctx, peer.name, sess, reader, writer)
        finally:
            writer.close()
            with contextlib.suppress(OSError, TimeoutError):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    async def _send_until_closed(
        self,
        ctx: PluginContext,
        peer: str,
        sess: OutboundSession,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
    ) -> None:
        """Send cycles until the peer closes (seen at once by a reader) or a write fails."""
        link = self.plugin.links[peer]
        watcher = asyncio.create_task(self._watch_closed(sess, reader), name=f"peers.eof.{peer}")
        sender = asyncio.create_task(
            self.plugin._send_cycles(
                ctx, peer, sess.seal, lambda frames: self._write(writer, frames, link), Progress()
            ),
            name=f"peers.send.{peer}",
        )
        tasks = {watcher, sender}
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.wait(tasks)
        for task in (sender, watcher):
            error = None if task.cancelled() else task.exception()
            if error is not None:
                raise error

    async def _watch_closed(self, sess: OutboundSession, reader: asyncio.StreamReader) -> None:
        """The listening side sends nothing after its challenge: EOF ends the link, bytes
        are a protocol error (raised by the session)."""
        while True:
            data = await reader.read(READ_CHUNK)
            if not data:
                return
            sess.feed(data)

    async def _write(
        self, writer: asyncio.StreamWriter, frames: list[bytes], link: LinkStats
    ) -> None:
        if not frames:
            return
        payload = b"".join(frames)
        writer.write(payload)
        async with asyncio.timeout(self.net.write_timeout_s):
            await writer.drain()
        link.bytes_out += len(payload)
        link.frames_out += len(frames)
