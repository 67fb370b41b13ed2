"""The peers plugin: exchange maps, centres and poses with the other robots (§3.2.3, Fig. 3.8).

Topology (the design decision, as in Fig. 3.8): **one TCP connection per ordered pair**.
Each robot dials every configured peer and sends on that connection only; it receives on
the connections the peers dialled to it. So a robot's data to a peer and the peer's data to
it never share a socket, a slow or dead peer costs only its own two links, and "who is
this?" is answered once per connection by the authenticated hello (:mod:`robotd.net.wire`),
not by which port it arrived on (the report used one receiving port per peer instead).

* Outbound (one task per peer): connect, read the peer's challenge, answer with our hello,
  then every ``net.pose_period_s`` send STATE (centre in our map frame, pose and depart in
  our centre frame), MERGE when a new result was published, and MAP when its version
  changed since it was last sent on this connection, at most every ``net.period_s`` (a new
  connection starts with the map): poses at the controller's pace, maps only when changed.
  Writes have a timeout; at most one cycle is ever pending, so nothing queues up behind a
  peer that stopped reading. Failures redial with jittered exponential backoff.
* Inbound (one task per connection): challenge, hello, then frames. Until its hello a
  connection holds one of a few pending slots, bounded in total and per source address
  (:mod:`robotd.net.admission`), for the short handshake budget; authenticated links do
  not count, so the configured peers keep theirs whatever strangers do. Read timeouts guard
  against silence (``silence_timeout_s``), a slow handshake and a frame that trickles in
  (``frame_timeout_s``, the slow-loris guard). Any bad frame closes the connection and is
  counted in :attr:`PeersPlugin.rejected` under its reason; the peer redials. Refusals are
  logged once per :data:`REFUSAL_LOG_S` and source with the count held back ("N refused
  from X"), and their counts published on ``peers_rejected`` for ``robotd ctl status``.
* Each STATE from a peer publishes its :class:`~robotd.messages.PeerState` on PEER_STATE
  (with its latest map and merge result), unless its centre or poses lie outside that
  peer's own map and margin (robotd/limits.py): such a state is dropped and counted.
  When its link drops the last state is published again with ``connected=False``;
  consumers read its age from ``received``. When a peer comes back with a new session id
  (it restarted, so its map frame is new) its old map and merge result are forgotten.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import os
import random
import socket
import time
from dataclasses import dataclass, field
from typing import Any, cast

from robotd import frames as fr
from robotd.backoff import backoff_s
from robotd.config import ConfigError, RobotConfig
from robotd.limits import OutOfBounds, check_center, check_near_map, map_box
from robotd.log import Throttle
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    MERGE,
    PEER_STATE,
    PEERS_REJECTED,
    Frames,
    MergeResult,
    OccupancyGrid,
    PeerState,
    Rejections,
    SceneCenter,
)
from robotd.net.admission import PendingSlots, source_of
from robotd.net.config import NetConfig, PeerAddress
from robotd.net.wire import (
    NONCE_BYTES,
    SESSION_BYTES,
    CompressedMap,
    InboundSession,
    KeyFileError,
    Limits,
    OutboundSession,
    State,
    WireError,
    compress_map,
    fleet_key_path,
    load_key,
)
from robotd.plugins import Plugin, PluginContext

READ_CHUNK = 64 * 1024
OFFLOAD_BYTES = 64 * 1024
"""Frames larger than this are authenticated and decoded in a worker thread."""
KEY_RETRY_S = 5.0
"""How often a robot without its fleet key file looks for it again."""
REFUSAL_LOG_S = 60.0
"""A refusal of one reason from one source is logged once per this, with the count."""
STATUS_S = 1.0
"""How often changed rejection counts are published (and held-back refusals logged)."""
UNAUTHENTICATED = "unauthenticated"
OTHER_SOURCES = "other sources"
"""Where refusals from sources beyond the log throttle's 64 keys are logged together."""
PENDING_MIN_AGE = 0.25
"""A source at its pending limit replaces its oldest connection by a new one only once that
one has had this share of the handshake budget (else the new one is refused, cheaply)."""


def backoff_delay(attempt: int, lo: float, hi: float, u: float) -> float:
    """Redial delay after ``attempt`` consecutive failures: ``min(hi, lo·2^attempt)`` with
    its upper half jittered by ``u`` ∈ [0, 1), so robots restarted together do not redial
    in lockstep."""
    cap = backoff_s(attempt, lo, hi)
    return cap * (0.5 + 0.5 * u)


def _lookup(tree: fr.FrameTree, target: str, source: str) -> fr.Pose2D | None:
    try:
        return tree.lookup(target, source)
    except fr.FrameError:
        return None


def local_state(
    seq: int, center: SceneCenter | None, frames: Frames | None, map_version: int | None
) -> State:
    """What we tell peers each cycle: the centre in our map frame, our pose and depart point
    in our centre frame (§3.2.3), each None while unknown."""
    pose = depart = None
    if frames is not None and fr.CENTER in frames.tree:
        pose = _lookup(frames.tree, fr.CENTER, fr.BASE_LINK)
        depart = _lookup(frames.tree, fr.CENTER, fr.DEPART)
    return State(
        seq=seq,
        center=None if center is None else (center.x, center.y),
        pose=pose,
        depart=depart,
        map_version=map_version,
    )


@dataclass
class LinkStats:
    """Traffic with one peer, both directions, since the plugin started."""

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0
    frames_out: int = 0
    connects_out: int = 0
    """Outbound connections that completed the handshake."""
    accepts_in: int = 0
    """Inbound connections that authenticated as this peer."""
    outbound_ends: collections.Counter[str] = field(default_factory=collections.Counter)
    """Why outbound attempts or links ended: "closed" by the peer, "timeout", a WireError
    reason (the peer's challenge failed: a wrong fleet key shows as "bad_mac"), an OSError."""
    rejected: collections.Counter[str] = field(default_factory=collections.Counter)
    """Inbound connections from this (authenticated) peer closed for a bad frame."""


@dataclass
class _Remote:
    """What we hold about one peer between its STATE messages."""

    session: bytes | None = None
    map: OccupancyGrid | None = None
    merge: MergeResult | None = None
    state: PeerState | None = None
    writer: asyncio.StreamWriter | None = None
    """The inbound connection currently accepted for this peer."""


class PeersPlugin(Plugin[NetConfig]):
    """Peer exchange over TCP with a fleet key (§3.2.3); see the module docstring.

    Reads the latest ``map``, ``merge``, ``center``, ``frames``. Publishes ``peer_state``,
    ``peers_rejected``.
    """

    name = "peers"
    section = "net"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.net = self.config
        self.limits = Limits.from_config(robot)
        self.key: bytes | None = None
        self.key_path, self.key_owner_only = fleet_key_path(robot, os.environ)
        if self.key_path is not None:
            try:
                self.key = load_key(self.key_path, owner_only=self.key_owner_only)
            except KeyFileError as exc:
                # A key not provisioned yet is waited for (the robot works alone meanwhile);
                # a key that is there but unusable is a configuration error.
                if self.key_path.exists():
                    raise ConfigError([f"net.key_file: {exc}"]) from None
        elif self.net.peers:
            raise ConfigError(["net.key_file: required when net.peers is not empty"])
        self.session = os.urandom(SESSION_BYTES)
        self.peer_names = frozenset(p.name for p in self.net.peers)
        self.links: dict[str, LinkStats] = {p.name: LinkStats() for p in self.net.peers}
        self.rejected: collections.Counter[str] = collections.Counter()
        """Every inbound connection closed (or refused, or state dropped) for bad input, by
        reason, authenticated or not."""
        self.unauthenticated: collections.Counter[str] = collections.Counter()
        """The part of ``rejected`` from connections that never authenticated."""
        self.pending: PendingSlots[asyncio.StreamWriter] = PendingSlots(
            self.net.max_pending,
            self.net.max_pending_per_source,
            PENDING_MIN_AGE * self.net.handshake_timeout_s,
        )
        self.unauthenticated_bytes_in = 0
        self.send_skipped: collections.Counter[str] = collections.Counter()
        """Own messages not sent because the peer would refuse them (too large, NaN...)."""
        self.port: int | None = None
        """The port we listen on, once bound (then ``listening`` is set)."""
        self.listening = asyncio.Event()
        self._remotes: dict[str, _Remote] = {p.name: _Remote() for p in self.net.peers}
        self._inbound: set[asyncio.Task[Any]] = set()
        self._map_lock = asyncio.Lock()
        self._map_src: OccupancyGrid | None = None
        self._map_wire: CompressedMap | None = None
        self._key_error = ""
        self._refusals = Throttle(REFUSAL_LOG_S, max_keys=64)
        self._published: dict[str, dict[str, int]] = {}

    def snapshot(self) -> dict[str, Any]:
        """Counters for status reports (plain data)."""
        return {
            "links": {name: dataclasses.asdict(s) for name, s in self.links.items()},
            "rejected": dict(self.rejected),
            "unauthenticated_bytes_in": self.unauthenticated_bytes_in,
            "send_skipped": dict(self.send_skipped),
        }

    def rejection_counts(self) -> dict[str, dict[str, int]]:
        """Rejections by origin (a peer, or ``unauthenticated``) and reason."""
        out = {name: dict(s.rejected) for name, s in self.links.items() if s.rejected}
        if self.unauthenticated:
            out[UNAUTHENTICATED] = dict(self.unauthenticated)
        return out

    async def run(self, ctx: PluginContext) -> None:
        if not self.net.peers:
            ctx.log.info("peers.idle", reason="no peers configured")
            await asyncio.get_running_loop().create_future()
            return
        while self.key is None:
            await self._wait_for_key(ctx)
        self.pending.protected = await self._peer_addresses()
        server = await asyncio.start_server(
            lambda r, w: self._spawn(ctx, r, w),
            self.net.listen_host,
            self.net.listen_port,
            limit=READ_CHUNK,
            backlog=self.net.listen_backlog,
        )
        self.port = int(server.sockets[0].getsockname()[1])
        self.listening.set()
        ctx.log.info("peers.listening", host=self.net.listen_host, port=self.port)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._report(ctx), name="peers.report")
                for peer in self.net.peers:
                    tg.create_task(self._dial_loop(ctx, peer), name=f"peers.dial.{peer.name}")
        finally:
            server.close()
            for task in self._inbound:
                task.cancel()
            if self._inbound:
                await asyncio.wait(self._inbound)
            await server.wait_closed()

    async def _wait_for_key(self, ctx: PluginContext) -> None:
        """No fleet key file yet: say so, work alone, and look again every few seconds."""
        assert self.key_path is not None
        try:
            self.key = await ctx.in_thread(load_key, self.key_path, self.key_owner_only)
        except KeyFileError as exc:
            if str(exc) != self._key_error:  # once per problem, not every retry
                ctx.log.error(
                    "peers.no_key",
                    error=str(exc),
                    hint="create it on every robot: head -c 32 /dev/urandom | base64 > FILE; "
                    "chmod 600 FILE",
                    retry_s=KEY_RETRY_S,
                )
                self._key_error = str(exc)
            await asyncio.sleep(KEY_RETRY_S)
        else:
            ctx.log.info("peers.key_loaded", path=str(self.key_path))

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

    async def _report(self, ctx: PluginContext) -> None:
        """Publish changed rejection counts for ``robotd ctl status``, and log the refusals
        held back whose period has run out ("N refused from X")."""
        while True:
            counts = self.rejection_counts()
            if counts != self._published:
                self._published = counts
                ctx.bus.publish(PEERS_REJECTED, Rejections(time.monotonic(), counts))
            for key, count in self._refusals.due():
                event, reason, origin = cast(tuple[str, str, str], key)
                ctx.log.warning(
                    event, reason=reason, origin=origin, count=count, period_s=REFUSAL_LOG_S
                )
            await asyncio.sleep(STATUS_S)

    def _warn_throttled(
        self, ctx: PluginContext, event: str, reason: str, origin: str, **fields: Any
    ) -> None:
        """A warning that can repeat at connection or cycle rate: once per REFUSAL_LOG_S for
        each (event, reason, origin), the rest counted and reported by :meth:`_report`."""
        overflow = (event, reason, OTHER_SOURCES)
        key = self._refusals.fold((event, reason, origin), overflow)
        if key == overflow:
            origin = OTHER_SOURCES
        held = self._refusals.allow(key)
        if held is not None:
            ctx.log.warning(event, reason=reason, origin=origin, suppressed=held, **fields)

    # --- receiving ---------------------------------------------------------------------------

    def _spawn(
        self, ctx: PluginContext, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        """A new inbound connection: it takes a pending slot (or is refused, or another
        connection is evicted for it), and its handler is a task of ours (referenced, named
        and cancelled at shutdown), not one the stream protocol owns."""
        peername = writer.get_extra_info("peername")
        remote, source = str(peername), source_of(peername)
        admission = self.pending.admit(source, writer, time.monotonic())
        if admission.evicted is not None:
            self._reject(ctx, "evicted", None, source, "a newer connection took its slot")
            admission.evicted.close()
        if not admission.admitted:
            self._reject(ctx, "pending_full", None, source, "no pending slot free")
            writer.close()
            return
        task = asyncio.get_running_loop().create_task(
            self._receive(ctx, reader, writer, remote, source), name=f"peers.inbound.{remote}"
        )
        self._inbound.add(task)
        task.add_done_callback(self._inbound.discard)
        # A task cancelled before its first step never runs its own cleanup: close here too.
        task.add_done_callback(lambda _task: writer.close())

    async def _receive(
        self,
        ctx: PluginContext,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        remote: str,
        source: str,
    ) -> None:
        assert self.key is not None
        net = self.net
        loop = asyncio.get_running_loop()
        sess = InboundSession(
            self.key, self.robot.name, self.peer_names, os.urandom(NONCE_BYTES), self.limits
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
                    self._reject(ctx, why, peer, source, "read timed out")
                    return
                if not data:
                    if sess.decoder.partial:
                        self._reject(ctx, "truncated", peer, source, "closed inside a frame")
                    return
                was_partial = sess.decoder.partial > 0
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
                        self._claim(ctx, peer, writer, sess.session, remote)
                    else:
                        self._deliver(ctx, peer, env.body)
                    self.links[peer].frames_in += 1
                if peer is None:
                    self.unauthenticated_bytes_in += len(data)
                else:
                    self.links[peer].bytes_in += len(data)
                if sess.decoder.partial == 0:
                    frame_started = None
                elif completed or not was_partial:
                    frame_started = loop.time()
        except WireError as exc:
            self._reject(ctx, exc.reason, peer, source, str(exc))
        except OSError as exc:
            ctx.log.debug("peers.inbound_error", peer=peer, remote=remote, error=repr(exc))
        finally:
            self.pending.release(writer)
            writer.close()
            if peer is not None and self._remotes[peer].writer is writer:
                self._remotes[peer].writer = None
                self._disconnected(ctx, peer)

    def _reject(
        self, ctx: PluginContext, reason: str, peer: str | None, source: str, detail: str
    ) -> None:
        """Count a refusal of input from ``peer`` (None: not authenticated) at ``source``;
        log it once per REFUSAL_LOG_S for each reason and origin."""
        self.rejected[reason] += 1
        if peer is not None:
            self.links[peer].rejected[reason] += 1
        else:
            self.unauthenticated[reason] += 1
        origin = source if peer is None else peer
        self._warn_throttled(ctx, "peers.rejected", reason, origin, source=source, detail=detail)

    def _claim(
        self,
        ctx: PluginContext,
        peer: str,
        writer: asyncio.StreamWriter,
        session: bytes | None,
        remote: str,
    ) -> None:
        """A connection authenticated as ``peer``: it replaces any older one (a restarted
        peer's old socket may linger half-open)."""
        rec = self._remotes[peer]
        old, rec.writer = rec.writer, writer
        if old is not None:
            old.close()
        if rec.session != session:
            if rec.session is not None:
                ctx.log.info("peers.restarted", peer=peer)
            rec.session, rec.map, rec.merge = session, None, None
        self.links[peer].accepts_in += 1
        ctx.log.info("peers.inbound", peer=peer, remote=remote)

    def _deliver(self, ctx: PluginContext, peer: str, body: object) -> None:
        rec = self._remotes[peer]
        now = time.monotonic()
        if isinstance(body, OccupancyGrid):
            rec.map = dataclasses.replace(body, stamp=now)
        elif isinstance(body, MergeResult):
            rec.merge = dataclasses.replace(body, stamp=now)
        elif isinstance(body, State):
            try:
                self._check_state(body, rec.map)
            except OutOfBounds as exc:
                self._reject(ctx, exc.reason, peer, "", str(exc))
                return
            link = self.links[peer]
            rec.state = PeerState(
                name=peer,
                received=now,
                seq=body.seq,
                center=body.center,
                pose=body.pose,
                depart=body.depart,
                map=rec.map,
                connected=True,
                merge=rec.merge,
                bytes_in=link.bytes_in,
                bytes_out=link.bytes_out,
            )
            ctx.bus.publish(PEER_STATE, rec.state)

    def _check_state(self, state: State, grid: OccupancyGrid | None) -> None:
        """The centre and poses of a peer against that peer's own map (robotd/limits.py);
        the wire already bounded them to ``limits.max_coord_m``."""
        if grid is None or state.center is None:
            return
        bounds, box = self.limits.bounds, map_box(grid)
        check_center(bounds, "its centre", *state.center, box)
        for what, pose in (("its pose", state.pose), ("its depart point", state.depart)):
            if pose is not None:
                check_near_map(bounds, what, pose, state.center, box)

    def _disconnected(self, ctx: PluginContext, peer: str) -> None:
        rec = self._remotes[peer]
        ctx.log.info("peers.inbound_closed", peer=peer, **self._traffic(peer))
        if rec.state is not None:
            link = self.links[peer]
            rec.state = dataclasses.replace(
                rec.state, connected=False, bytes_in=link.bytes_in, bytes_out=link.bytes_out
            )
            ctx.bus.publish(PEER_STATE, rec.state)

    def _traffic(self, peer: str) -> dict[str, int]:
        link = self.links[peer]
        return {"bytes_in": link.bytes_in, "bytes_out": link.bytes_out}

    # --- sending ---------------------------------------------------------------------------

    async def _dial_loop(self, ctx: PluginContext, peer: PeerAddress) -> None:
        link = self.links[peer.name]
        attempt = 0
        while True:
            before = link.connects_out
            try:
                await self._dial_once(ctx, peer)
                reason = "closed"
            except WireError as exc:
                reason = exc.reason
                self._warn_throttled(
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
        assert self.key is not None
        link = self.links[peer.name]
        async with asyncio.timeout(self.net.connect_timeout_s):
            reader, writer = await asyncio.open_connection(peer.host, peer.port, limit=READ_CHUNK)
        try:
            sess = OutboundSession(self.key, self.robot.name, peer.name, self.session, self.limits)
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
            ctx.log.info("peers.outbound", peer=peer.name, **self._traffic(peer.name))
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
        watcher = asyncio.create_task(self._watch_closed(sess, reader), name=f"peers.eof.{peer}")
        sender = asyncio.create_task(
            self._send_cycles(ctx, peer, sess, writer), name=f"peers.send.{peer}"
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

    async def _send_cycles(
        self, ctx: PluginContext, peer: str, sess: OutboundSession, writer: asyncio.StreamWriter
    ) -> None:
        link = self.links[peer]
        bus = ctx.bus
        loop = asyncio.get_running_loop()
        sent_version: int | None = None
        sent_merge: MergeResult | None = None
        tick = min(self.net.pose_period_s, self.net.period_s)
        next_at = map_due = loop.time()
        seq = 0
        while True:
            seq += 1
            frames: list[bytes] = []
            grid = bus.latest(MAP)
            if grid is not None and grid.version != sent_version and loop.time() >= map_due:
                wire_map = await self._compressed(ctx, grid)
                if self._seal(ctx, sess, wire_map, frames):
                    sent_version = grid.version
                    map_due = loop.time() + self.net.period_s
            merge = bus.latest(MERGE)
            if merge is not None and merge is not sent_merge:
                self._seal(ctx, sess, merge, frames)
                sent_merge = merge
            state = local_state(seq, bus.latest(CENTER), bus.latest(FRAMES), sent_version)
            self._seal(ctx, sess, state, frames)
            await self._write(writer, frames, link)
            next_at += tick
            now = loop.time()
            next_at = max(next_at, now)
            await asyncio.sleep(next_at - now)

    def _seal(
        self,
        ctx: PluginContext,
        sess: OutboundSession,
        body: State | CompressedMap | MergeResult,
        out: list[bytes],
    ) -> bool:
        try:
            out.append(sess.seal(body))
        except WireError as exc:
            self.send_skipped[exc.reason] += 1
            what = type(body).__name__
            self._warn_throttled(
                ctx, "peers.not_sent", f"{what}:{exc.reason}", sess.peer, error=str(exc)
            )
            return False
        return True

    async def _compressed(self, ctx: PluginContext, grid: OccupancyGrid) -> CompressedMap:
        """The wire form of ``grid``, compressed once (in a thread) for all peers."""
        async with self._map_lock:
            if self._map_wire is None or self._map_src is not grid:
                self._map_wire = await ctx.in_thread(compress_map, grid, self.net.zlib_level)
                self._map_src = grid
            return self._map_wire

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
