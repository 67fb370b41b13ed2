"""The operator link, the robot's end: the ``operator`` plugin (the station is robotd/station/).

The report's operator clicked each robot's scene centre in RViz and watched the maps merge;
here a station on the operator's computer dials each robot's operator port
(``net.operator.listen_port``) and speaks :mod:`robotd.net.wire`'s operator protocol with
its own key: a robot takes commands only from the operators its config names
(``net.operators: [{name, key_file}]``). Per connection:

* in: the station's hello (sealed with one of those operators' keys, else the connection
  is closed and counted: no frame but the challenge ever goes out), then SUBSCRIBE and
  commands. CENTER (the robot's map frame) and GOAL are checked like ``robotd ctl``'s and
  published on ``center`` / ``nav_goal``; STOP publishes ``nav_stop`` and a zero teleop
  command; TELEOP puts the panel's Twist in the velocity mux's TELEOP slot (clamped to
  ``teleop_max_*`` and the base's limits), whose deadman (``nav.safety.teleop_timeout_s``,
  0.5 s) stops the robot after the last one. The first teleop command of a session stops the
  mission (``nav_stop``): when the operator lets go, the robot holds still rather than
  resuming a goal from wherever it was driven to. Every command but TELEOP is acknowledged.
* out: a REPORT every ``status_period_s`` (state, (d, θ), centre, pose and depart point,
  SLAM updates, the merge in use, the mission, each peer's link age, faults); if
  subscribed, each new map version (compressed once for the stations and the peers, off the
  loop) and the latest scan every ``scan_period_s``, in the same write as a report. A
  station that stops reading is dropped after ``write_timeout_s``; nothing queues up behind
  it.
"""

from __future__ import annotations

import asyncio
import collections
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robotd.aio import ConnectionTasks
from robotd.bus import Subscription, select
from robotd.config import ConfigError, RobotConfig
from robotd.limits import OutOfBounds, check_operator_center, check_operator_goal
from robotd.log import Throttle
from robotd.messages import CENTER as CENTER_TOPIC
from robotd.messages import (
    CMD_VEL,
    DEVICE,
    NAV_GOAL,
    NAV_STOP,
    OPERATOR_LINKS,
    PEER_STATE,
    SCAN,
    DeviceStatus,
    NavGoal,
    NavStop,
    OccupancyGrid,
    OperatorLinks,
    PeerState,
    Scan,
    SceneCenter,
    VelocityCommand,
    VelocitySource,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.net.config import NetConfig
from robotd.net.operator import (
    OPERATOR_GOAL_ID_BASE,
    RobotView,
    operator_key_path,
    robot_report,
    scan_report,
)
from robotd.net.wire.base import (
    NONCE_BYTES,
    KeyFileError,
    Limits,
    WireError,
    load_key,
)
from robotd.net.wire.operator_bodies import (
    Ack,
    CenterCommand,
    GoalCommand,
    StopCommand,
    Subscribe,
    TeleopCommand,
)
from robotd.net.wire.peer_bodies import CompressedMap, compressed
from robotd.net.wire.sessions import OperatorInbound
from robotd.plugins import Plugin, PluginContext

READ_CHUNK = 64 * 1024
KEY_RETRY_S = 5.0
"""How often an operator key not provisioned yet is looked for again."""
REFUSAL_LOG_S = 60.0
"""A refusal of one reason is logged once per this, with the count held back."""
LINKS_PERIOD_S = 1.0
"""How often :class:`OperatorLinks` is published while a station is attached."""


class CommandRefused(ValueError):
    """A command that cannot be carried out; its message goes back in the ack."""


def clamp(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))


@dataclass(eq=False)
class _Station:
    """One authenticated operator connection."""

    operator: str
    remote: str
    writer: asyncio.StreamWriter
    sess: OperatorInbound
    maps: bool = False
    scans: bool = False
    bytes_out: int = 0
    sent_map: int | None = None


class OperatorPlugin(Plugin[NetConfig]):
    """The robot's end of the operator link; see the module docstring.

    Reads the latest of many topics (for its reports), ``scan``, ``map``. Publishes
    ``center``, ``nav_goal``, ``nav_stop``, ``cmd_vel`` (teleop).
    """

    name = "operator"
    section = "net"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg = self.config.operator
        self.limits = Limits.from_config(robot)
        self.key_paths: dict[str, tuple[Path, bool]] = {
            op.name: operator_key_path(robot, op, os.environ) for op in self.config.operators
        }
        self.keys: dict[str, bytes] = {}
        for name, (path, owner_only) in self.key_paths.items():
            try:
                self.keys[name] = load_key(path, owner_only)
            except KeyFileError as exc:
                # Not provisioned yet: looked for again; present but unusable: a config error.
                if path.exists():
                    raise ConfigError([f"net.operators[{name}].key_file: {exc}"]) from None
        self.port: int | None = None
        self.listening = asyncio.Event()
        self.rejected: collections.Counter[str] = collections.Counter()
        """Connections closed for bad input or refused, by reason."""
        self.commands: collections.Counter[str] = collections.Counter()
        self.view = RobotView()
        self._stations: set[_Station] = set()
        self._connections = ConnectionTasks()
        self._seq = 0
        self._next_goal = OPERATOR_GOAL_ID_BASE
        self._teleop_last = -math.inf
        self._map_wanted = asyncio.Event()
        self._refusals = Throttle(REFUSAL_LOG_S)
        self._missing_logged: set[str] = set()
        self.send_cpu_s = 0.0
        """CPU seconds spent on what we send stations (:class:`OperatorLinks`)."""

    def snapshot(self) -> dict[str, Any]:
        return {
            "stations": sorted(s.operator for s in self._stations),
            "rejected": dict(self.rejected),
            "commands": dict(self.commands),
            "send_cpu_s": self.send_cpu_s,
        }

    def _publish_links(self, ctx: PluginContext) -> None:
        stations = tuple(sorted(s.operator for s in self._stations))
        ctx.bus.publish(
            OPERATOR_LINKS,
            OperatorLinks(time.monotonic(), stations, dict(self.commands), self.send_cpu_s),
        )

    async def run(self, ctx: PluginContext) -> None:
        if not self.key_paths:
            ctx.log.info("operator.idle", reason="no operators configured")
            await asyncio.get_running_loop().create_future()
            return
        bus = ctx.bus
        peers = bus.subscribe(PEER_STATE, "queue", maxsize=64, name="operator.peers")
        devices = bus.subscribe(DEVICE, "queue", maxsize=64, name="operator.devices")
        maps = bus.subscribe(MAP_TOPIC, "latest", name="operator.map")
        server = await asyncio.start_server(
            lambda r, w: self._spawn(ctx, r, w),
            self.cfg.listen_host,
            self.cfg.listen_port,
            limit=READ_CHUNK,
        )
        self.port = int(server.sockets[0].getsockname()[1])
        self.listening.set()
        ctx.log.info(
            "operator.listening",
            host=self.cfg.listen_host,
            port=self.port,
            operators=sorted(self.key_paths),
        )
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._watch(peers, devices), name="operator.watch")
                tg.create_task(self._report_loop(ctx), name="operator.report")
                tg.create_task(self._map_loop(ctx, maps), name="operator.map")
                if len(self.keys) < len(self.key_paths):
                    tg.create_task(self._key_loop(ctx), name="operator.keys")
        finally:
            await self._connections.close(server)
            for sub in (peers, devices, maps):
                sub.close()

    async def _key_loop(self, ctx: PluginContext) -> None:
        """Operators whose key file is not there yet: say so once, look again every few s."""
        while len(self.keys) < len(self.key_paths):
            for name, (path, owner_only) in self.key_paths.items():
                if name in self.keys:
                    continue
                try:
                    self.keys[name] = await ctx.in_thread(load_key, path, owner_only)
                except KeyFileError as exc:
                    if name not in self._missing_logged:
                        self._missing_logged.add(name)
                        ctx.log.error(
                            "operator.no_key", operator=name, error=str(exc), retry_s=KEY_RETRY_S
                        )
                else:
                    ctx.log.info("operator.key_loaded", operator=name, path=str(path))
            await asyncio.sleep(KEY_RETRY_S)

    async def _watch(self, peers: Subscription[PeerState], devices: Subscription[Any]) -> None:
        async for _, msg in select(peers, devices):
            if isinstance(msg, PeerState):
                self.view.peers[msg.name] = msg
            elif isinstance(msg, DeviceStatus):
                self.view.devices[msg.device] = msg

    # --- connections -------------------------------------------------------------------

    def _refuse(self, ctx: PluginContext, reason: str, remote: str, detail: str) -> None:
        self.rejected[reason] += 1
        held = self._refusals.allow(reason)
        if held is not None:
            ctx.log.warning(
                "operator.rejected", reason=reason, remote=remote, detail=detail, suppressed=held
            )

    def _spawn(
        self, ctx: PluginContext, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        remote = str(writer.get_extra_info("peername"))
        if len(self._connections) >= self.cfg.max_clients:
            self._refuse(ctx, "too_many_connections", remote, "")
            writer.close()
            return
        self._connections.spawn(
            writer, lambda: self._serve(ctx, reader, writer, remote), f"operator.conn.{remote}"
        )

    async def _serve(
        self,
        ctx: PluginContext,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        remote: str,
    ) -> None:
        sess = OperatorInbound(self.keys, self.robot.name, os.urandom(NONCE_BYTES), self.limits)
        station: _Station | None = None
        try:
            writer.write(sess.challenge())
            async with asyncio.timeout(self.cfg.handshake_timeout_s):
                await writer.drain()
                envelopes: list[Any] = []
                while sess.operator is None:
                    data = await reader.read(READ_CHUNK)
                    if not data:
                        return
                    envelopes = sess.feed(data)
            assert sess.operator is not None
            station = _Station(sess.operator, remote, writer, sess)
            writer.write(sess.welcome())
            self._stations.add(station)
            self._publish_links(ctx)
            ctx.log.info("operator.connected", operator=station.operator, remote=remote)
            for env in envelopes[1:]:
                self._command(ctx, station, env.body)
            while True:
                data = await reader.read(READ_CHUNK)
                if not data:
                    return
                for env in sess.feed(data):
                    self._command(ctx, station, env.body)
        except TimeoutError:
            self._refuse(ctx, "handshake_timeout", remote, "no hello in time")
        except WireError as exc:
            self._refuse(ctx, exc.reason, remote, str(exc))
        except OSError as exc:
            ctx.log.debug("operator.connection_error", remote=remote, error=repr(exc))
        finally:
            writer.close()
            if station is not None:
                self._stations.discard(station)
                self._publish_links(ctx)
                ctx.log.info("operator.disconnected", operator=station.operator, remote=remote)

    # --- commands -----------------------------------------------------------------------

    def _command(self, ctx: PluginContext, station: _Station, body: object) -> None:
        now = time.monotonic()
        if isinstance(body, TeleopCommand):
            self.commands["teleop"] += 1
            self._teleop(ctx, station.operator, body, now)
            return
        if isinstance(body, Subscribe):
            station.maps, station.scans = body.maps, body.scans
            station.sent_map = None
            self._map_wanted.set()
            return
        assert isinstance(body, CenterCommand | GoalCommand | StopCommand)
        self.commands[type(body).__name__] += 1
        try:
            self._apply(ctx, station.operator, body, now)
        except CommandRefused as exc:
            ctx.log.warning("operator.refused", operator=station.operator, error=str(exc))
            ack = Ack(body.seq, False, str(exc)[:200])
        else:
            ack = Ack(body.seq, True)
        self._write({station: [station.sess.seal(ack)]})

    def _apply(
        self,
        ctx: PluginContext,
        operator: str,
        cmd: CenterCommand | GoalCommand | StopCommand,
        now: float,
    ) -> None:
        bus = ctx.bus
        if isinstance(cmd, StopCommand):
            bus.publish(NAV_STOP, NavStop(now, f"operator {operator}"))
            bus.publish(CMD_VEL, VelocityCommand.stop(now, VelocitySource.TELEOP))
            self._teleop_last = -math.inf
            self.view.teleop_since = None
            ctx.log.info("operator stop", operator=operator)
        elif isinstance(cmd, CenterCommand):
            try:
                check_operator_center(self.robot, cmd.x, cmd.y, bus.latest(MAP_TOPIC))
            except OutOfBounds as exc:
                raise CommandRefused(str(exc)) from None
            bus.publish(CENTER_TOPIC, SceneCenter(now, cmd.x, cmd.y))
            ctx.log.info("operator centre", operator=operator, x=cmd.x, y=cmd.y)
        else:
            center = bus.latest(CENTER_TOPIC)
            xy = None if center is None else (center.x, center.y)
            try:
                check_operator_goal(
                    self.robot, cmd.d, cmd.theta, cmd.speed, cmd.direction, xy,
                    bus.latest(MAP_TOPIC),
                )  # fmt: skip
            except OutOfBounds as exc:
                raise CommandRefused(str(exc)) from None
            self._next_goal += 1
            theta = math.atan2(math.sin(cmd.theta), math.cos(cmd.theta))
            bus.publish(
                NAV_GOAL, NavGoal(now, cmd.d, theta, cmd.speed, cmd.direction, self._next_goal)
            )
            ctx.log.info(
                "operator goal",
                operator=operator,
                d=cmd.d,
                theta_deg=round(math.degrees(theta), 2),
                goal_id=self._next_goal,
            )

    def _teleop(self, ctx: PluginContext, operator: str, cmd: TeleopCommand, now: float) -> None:
        """The panel's Twist into the mux's TELEOP slot; a new session stops the mission."""
        timeout = self.robot.nav.safety.teleop_timeout_s
        if now - self._teleop_last > timeout:
            ctx.bus.publish(NAV_STOP, NavStop(now, f"teleop by {operator}"))
            ctx.log.info("operator teleop", operator=operator)
            self.view.teleop_since = now
        self._teleop_last = now
        base = self.robot.devices.base
        v = clamp(cmd.v, min(self.cfg.teleop_max_v, base.max_v))
        omega = clamp(cmd.omega, min(self.cfg.teleop_max_omega, base.max_omega))
        ctx.bus.publish(CMD_VEL, VelocityCommand(now, v, omega, VelocitySource.TELEOP))

    # --- sending ------------------------------------------------------------------------

    def _write(self, stations: Mapping[_Station, list[bytes]]) -> list[_Station]:
        """Queue frames on each station's connection; the stations whose socket did not take
        them all at once (``_drain`` waits for those)."""
        backed_up = []
        for station, frames in stations.items():
            if not frames or station.writer.is_closing():
                continue
            payload = b"".join(frames)
            station.writer.write(payload)
            station.bytes_out += len(payload)
            if station.writer.transport.get_write_buffer_size():
                backed_up.append(station)
        return backed_up

    async def _drain(self, stations: list[_Station]) -> None:
        """Wait for what waits in these stations' buffers to leave; a station that takes
        longer than ``write_timeout_s`` is dropped (its link redials)."""

        async def one(station: _Station) -> None:
            try:
                async with asyncio.timeout(self.cfg.write_timeout_s):
                    await station.writer.drain()
            except (TimeoutError, OSError):
                station.writer.close()

        if stations:
            await asyncio.gather(*(one(s) for s in stations))

    async def _report_loop(self, ctx: PluginContext) -> None:
        """A report to every station each ``status_period_s``; to those that asked for
        scans, the latest scan with it, at most each ``scan_period_s``. One write per
        station and period: on a robot's CPU, the link costs mostly its socket writes."""
        loop = asyncio.get_running_loop()
        period = self.cfg.status_period_s
        timeout = self.robot.nav.safety.teleop_timeout_s
        deadline = loop.time()
        scan_seq, scan_due, last_scan = 0, 0.0, None
        published = 0.0
        while True:
            now = time.monotonic()
            if self.view.teleop_since is not None and now - self._teleop_last > timeout:
                ctx.log.info("operator teleop ended", held_s=round(now - self.view.teleop_since, 1))
                self.view.teleop_since = None
            if self._stations:
                cpu = time.thread_time()
                self._seq += 1
                report = robot_report(self._seq, ctx.bus, self.view, now)
                scan: Scan | None = ctx.bus.latest(SCAN)
                extra = None
                wanted = any(s.scans for s in self._stations)
                if wanted and scan is not None and scan is not last_scan and now >= scan_due:
                    scan_seq += 1
                    extra, last_scan = scan_report(scan_seq, scan), scan
                    scan_due = now + self.cfg.scan_period_s - 0.5 * period  # tick jitter
                frames = {s: [s.sess.seal(report)] for s in list(self._stations)}
                for station, out in frames.items():
                    if extra is not None and station.scans:
                        out.append(station.sess.seal(extra))
                backed_up = self._write(frames)
                self.send_cpu_s += time.thread_time() - cpu
                if now - published >= LINKS_PERIOD_S:
                    self._publish_links(ctx)
                    published = now
                await self._drain(backed_up)
            deadline = max(deadline + period, loop.time())
            await asyncio.sleep(deadline - loop.time())

    async def _map_loop(self, ctx: PluginContext, maps: Subscription[OccupancyGrid]) -> None:
        """Each new map version to every station that asked for maps; a station that just
        subscribed gets the current one at once."""
        while True:
            arrived = asyncio.ensure_future(maps.get())
            wanted = asyncio.ensure_future(self._map_wanted.wait())
            try:
                await asyncio.wait({arrived, wanted}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                arrived.cancel()
                wanted.cancel()
            self._map_wanted.clear()
            grid = ctx.bus.latest(MAP_TOPIC)
            stations = [s for s in self._stations if s.maps]
            if grid is None or all(s.sent_map == grid.version for s in stations):
                continue
            wire_map = await self._compressed(ctx, grid)
            cpu = time.thread_time()
            frames: dict[_Station, list[bytes]] = {}
            for s in stations:
                if s.sent_map == grid.version:
                    continue
                s.sent_map = grid.version
                try:
                    frames[s] = [s.sess.seal(wire_map)]
                except WireError as exc:
                    self._refuse(ctx, f"map_not_sent:{exc.reason}", s.remote, str(exc))
            backed_up = self._write(frames)
            self.send_cpu_s += time.thread_time() - cpu
            await self._drain(backed_up)

    async def _compressed(self, ctx: PluginContext, grid: OccupancyGrid) -> CompressedMap:
        """The wire form of ``grid``, compressed once (in a thread) for every station and
        the peers: its CPU counts here only if the peers did not compress it first."""
        wire, cpu = await ctx.in_thread(compressed, grid, self.robot.net.zlib_level)
        self.send_cpu_s += cpu
        return wire
