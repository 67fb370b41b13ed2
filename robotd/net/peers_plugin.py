"""The peers plugin: exchange maps, centres and poses with the other robots (§3.2.3, Fig. 3.8).

This module is the plugin: the part that does not depend on how bytes travel; what it
shares with its transports is in :mod:`robotd.net.peers`. The transports are
:mod:`robotd.net.tcp` (``net.transport: tcp``, the default: one TCP
connection per ordered pair of configured peers) and :mod:`robotd.net.zenoh` (pub/sub for
fleets beyond a handful, robots found by name). Both carry the same authenticated frames
(:mod:`robotd.net.wire`) and end in the same calls here:

* What goes out: every ``net.pose_period_s`` a STATE (centre in our map frame, pose and
  depart in our centre frame), MERGE when a new result was published, and MAP when its
  version changed since it was last sent, at most every ``net.period_s`` (a new link starts
  with the map): poses at the controller's pace, maps only when changed
  (:meth:`PeersPlugin._send_cycles`). A body the peer would refuse is counted in
  ``send_skipped`` and not sent.
* What comes in: a transport authenticates a peer's session (:meth:`PeersPlugin._claim`)
  and hands over its bodies (:meth:`PeersPlugin._deliver`). Each STATE publishes its
  :class:`~robotd.messages.PeerState` on PEER_STATE (with its latest map and merge result),
  unless its centre or poses lie outside that peer's own map and margin (robotd/limits.py):
  such a state is dropped and counted. When a peer's link ends or it goes silent for
  ``silence_timeout_s`` the last state is published again with ``connected=False``
  (:meth:`PeersPlugin._disconnected`); consumers read its age from ``received``. When a
  peer comes back with a new session id (it restarted, so its map frame is new) its old
  map and merge result are forgotten.
* Every refusal is counted in :attr:`PeersPlugin.rejected` under its reason, logged once
  per :data:`REFUSAL_LOG_S` and origin with the count held back ("N refused from X"), and
  the counts are published on ``peers_rejected`` for ``robotd ctl status``.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import os
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, cast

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
    MergeResult,
    OccupancyGrid,
    PeerState,
    Rejections,
)
from robotd.net.config import NetConfig
from robotd.net.peers import (
    LinkStats,
    Outgoing,
    Progress,
    Transport,
    local_state,
)
from robotd.net.wire.base import (
    SESSION_BYTES,
    KeyFileError,
    Limits,
    WireError,
    fleet_key_path,
    load_key,
)
from robotd.net.wire.peer_bodies import CompressedMap, State, compressed
from robotd.plugins import Plugin, PluginContext

KEY_RETRY_S = 5.0
"""How often a robot without its fleet key file looks for it again."""
REFUSAL_LOG_S = 60.0
"""A refusal of one reason from one source is logged once per this, with the count."""
STATUS_S = 1.0
"""How often changed rejection counts are published (and held-back refusals logged)."""
UNAUTHENTICATED = "unauthenticated"
OTHER_SOURCES = "other sources"
"""Where refusals from sources beyond the log throttle's 64 keys are logged together."""


@dataclass
class _Remote:
    """What we hold about one peer between its STATE messages."""

    session: bytes | None = None
    map: OccupancyGrid | None = None
    merge: MergeResult | None = None
    state: PeerState | None = None
    link: object | None = None
    """The transport's token of the link currently accepted for this peer."""


class PeersPlugin(Plugin[NetConfig]):
    """Peer exchange with a fleet key (§3.2.3), over TCP or Zenoh; see the module docstring.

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
        self.zenoh = self.net.transport == "zenoh"
        self.has_peers = bool(self.net.zenoh.allow if self.zenoh else self.net.peers)
        if self.key_path is not None:
            try:
                self.key = load_key(self.key_path, owner_only=self.key_owner_only)
            except KeyFileError as exc:
                # A key not provisioned yet is waited for (the robot works alone meanwhile);
                # a key that is there but unusable is a configuration error.
                if self.key_path.exists():
                    raise ConfigError([f"net.key_file: {exc}"]) from None
        elif self.has_peers:
            raise ConfigError(["net.key_file: required when the robot has peers"])
        self.session = os.urandom(SESSION_BYTES)
        self.links: dict[str, LinkStats] = {p.name: LinkStats() for p in self.net.peers}
        """Per peer: the configured ones (TCP), or those heard so far (Zenoh)."""
        self.rejected: collections.Counter[str] = collections.Counter()
        """Every input refused (connection closed, frame or state dropped) for bad input, by
        reason, authenticated or not."""
        self.unauthenticated: collections.Counter[str] = collections.Counter()
        """The part of ``rejected`` from sources that never authenticated."""
        self.unauthenticated_bytes_in = 0
        self.send_skipped: collections.Counter[str] = collections.Counter()
        """Own messages not sent because the peer would refuse them (too large, NaN...)."""
        self.port: int | None = None
        """The TCP port we listen on, once bound (then ``listening`` is set)."""
        self.listening = asyncio.Event()
        """Set once the transport is up."""
        self.transport: Transport | None = None
        """The transport in use (robotd.net.tcp or robotd.net.zenoh), once running."""
        self._remotes: dict[str, _Remote] = {p.name: _Remote() for p in self.net.peers}
        self._key_error = ""
        self._refusals = Throttle(REFUSAL_LOG_S, max_keys=64)
        self._published: dict[str, dict[str, int]] = {}

    def link(self, peer: str) -> LinkStats:
        """The traffic counters of ``peer`` (created when a Zenoh peer is first heard)."""
        stats = self.links.get(peer)
        if stats is None:
            stats = self.links[peer] = LinkStats()
            self._remotes[peer] = _Remote()
        return stats

    def snapshot(self) -> dict[str, Any]:
        """Counters for status reports (plain data)."""
        return {
            "links": {name: dataclasses.asdict(s) for name, s in self.links.items()},
            "rejected": dict(self.rejected),
            "unauthenticated_bytes_in": self.unauthenticated_bytes_in,
            "send_skipped": dict(self.send_skipped),
            "transport": {} if self.transport is None else self.transport.counters(),
        }

    def rejection_counts(self) -> dict[str, dict[str, int]]:
        """Rejections by origin (a peer, or ``unauthenticated``) and reason."""
        out = {name: dict(s.rejected) for name, s in self.links.items() if s.rejected}
        if self.unauthenticated:
            out[UNAUTHENTICATED] = dict(self.unauthenticated)
        return out

    async def run(self, ctx: PluginContext) -> None:
        if not self.has_peers:
            ctx.log.info("peers.idle", reason="no peers configured")
            await asyncio.get_running_loop().create_future()
            return
        while self.key is None:
            await self._wait_for_key(ctx)
        transport: Transport
        if self.zenoh:
            from robotd.net.zenoh import ZenohTransport

            transport = ZenohTransport(self, self.key)
        else:
            from robotd.net.tcp import TcpTransport

            transport = TcpTransport(self, self.key)
        self.transport = transport
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._report(ctx), name="peers.report")
            tg.create_task(transport.run(ctx), name="peers.transport")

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

    def _reject(
        self, ctx: PluginContext, reason: str, peer: str | None, source: str, detail: str
    ) -> None:
        """Count a refusal of input from ``peer`` (None: not authenticated) at ``source``;
        log it once per REFUSAL_LOG_S for each reason and origin."""
        self.rejected[reason] += 1
        if peer is not None:
            self.link(peer).rejected[reason] += 1
        else:
            self.unauthenticated[reason] += 1
        origin = source if peer is None else peer
        self._warn_throttled(ctx, "peers.rejected", reason, origin, source=source, detail=detail)

    def _claim(
        self, ctx: PluginContext, peer: str, link: object, session: bytes | None, remote: str
    ) -> object | None:
        """A link authenticated as ``peer``'s session: it replaces any older one (returned,
        for the transport to close: a restarted peer's old socket may linger half-open)."""
        rec = self._remotes[peer]
        old, rec.link = rec.link, link
        if rec.session != session:
            if rec.session is not None:
                ctx.log.info("peers.restarted", peer=peer)
            rec.session, rec.map, rec.merge = session, None, None
        self.link(peer).accepts_in += 1
        ctx.log.info("peers.inbound", peer=peer, remote=remote)
        return old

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

    def _disconnected(self, ctx: PluginContext, peer: str, link: object) -> None:
        """``link`` of ``peer`` ended: if it was the accepted one, the peer is disconnected."""
        rec = self._remotes[peer]
        if rec.link is not link:
            return
        rec.link = None
        ctx.log.info("peers.inbound_closed", peer=peer, **self._traffic(peer))
        if rec.state is not None:
            stats = self.links[peer]
            rec.state = dataclasses.replace(
                rec.state, connected=False, bytes_in=stats.bytes_in, bytes_out=stats.bytes_out
            )
            ctx.bus.publish(PEER_STATE, rec.state)

    def _traffic(self, peer: str) -> dict[str, int]:
        link = self.links[peer]
        return {"bytes_in": link.bytes_in, "bytes_out": link.bytes_out}

    # --- sending ---------------------------------------------------------------------------

    async def _send_cycles(
        self,
        ctx: PluginContext,
        label: str,
        seal: Callable[[Outgoing], bytes],
        write: Callable[[list[bytes]], Awaitable[None]],
        progress: Progress,
    ) -> None:
        """Every ``pose_period_s``: the new map (if due), the new merge result, our state;
        each sealed by ``seal`` and written together by ``write``."""
        bus = ctx.bus
        loop = asyncio.get_running_loop()
        tick = min(self.net.pose_period_s, self.net.period_s)
        next_at = loop.time()
        progress.map_due = min(progress.map_due, next_at)
        while True:
            progress.seq += 1
            frames: list[bytes] = []
            grid = bus.latest(MAP)
            if (
                grid is not None
                and grid.version != progress.map_version
                and loop.time() >= progress.map_due
            ):
                wire_map = await self._compressed(ctx, grid)
                if self._seal(ctx, label, seal, wire_map, frames):
                    progress.map_version = grid.version
                    progress.map_due = loop.time() + self.net.period_s
            merge = bus.latest(MERGE)
            if merge is not None and merge is not progress.merge:
                self._seal(ctx, label, seal, merge, frames)
                progress.merge = merge
            state = local_state(
                progress.seq, bus.latest(CENTER), bus.latest(FRAMES), progress.map_version
            )
            self._seal(ctx, label, seal, state, frames)
            if frames:
                await write(frames)
            next_at += tick
            now = loop.time()
            next_at = max(next_at, now)
            await asyncio.sleep(next_at - now)

    def _seal(
        self,
        ctx: PluginContext,
        label: str,
        seal: Callable[[Outgoing], bytes],
        body: Outgoing,
        out: list[bytes],
    ) -> bool:
        try:
            out.append(seal(body))
        except WireError as exc:
            self.send_skipped[exc.reason] += 1
            what = type(body).__name__
            self._warn_throttled(
                ctx, "peers.not_sent", f"{what}:{exc.reason}", label, error=str(exc)
            )
            return False
        return True

    async def _compressed(self, ctx: PluginContext, grid: OccupancyGrid) -> CompressedMap:
        """The wire form of ``grid``, compressed once (in a thread) for all peers and the
        stations."""
        wire, _ = await ctx.in_thread(compressed, grid, self.net.zlib_level)
        return wire
