"""Bumper safety and the velocity mux (§3.2.2 last measure; Fig. 3.9's cmd_vel_mux).

The safety layer does not trust the controller: it sits between every velocity source and
the base. A bumper press publishes a stop on BASE_CMD from the handler of that very Bumper
message (so within the Kobuki packet that reported it), then backs off a small distance,
stops and reports on SAFETY. A cliff or a wheel drop stops the base while it lasts.

Otherwise the mux forwards the highest-priority source (safety > teleop > controller) whose
last command is still fresh, and a stop when every source fell silent. It re-sends its
output at ``mux_rate_hz`` so the driver's deadman stays fed. A teleop command older than
``teleop_timeout_s`` is stale: the operator's panel went quiet, the base stops (the deadman).

The obstacle guards of §3.2.2 (:func:`robotd.nav.obstacles.motion_blocked`: no recent scan,
the lidar sectors, the pretreated map) hold teleop's forward or backward motion here, where
every teleop command passes; turning in place stays allowed. The controller's commands are
guarded by the nav plugin with the same function, since its verdict there also decides
detours. A held teleop command is reported once on ``safety`` (kind ``guard``).

:class:`~robotd.nav.safety.core.Mux` and :class:`~robotd.nav.safety.core.SafetyLatch` are
pure; :class:`SafetyPlugin` wires them to the bus.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from robotd.bus import Bus, Subscription
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, MAP, FrameError, Pose2D
from robotd.log import Throttle
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    CMD_VEL,
    FRAMES,
    ODOM,
    SAFETY,
    SCAN,
    Bumper,
    OccupancyGrid,
    Odometry,
    SafetyEvent,
    VelocityCommand,
    VelocitySource,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav.config import SafetyConfig
from robotd.nav.obstacles import InflatedMap, motion_blocked, pretreat
from robotd.nav.safety.core import Hazard, Mux, SafetyLatch
from robotd.plugins import Plugin, PluginContext

GUARD_LOG_S = 60.0
"""A teleop command held by the guards is logged once per this (with the count)."""


class SafetyPlugin(Plugin[SafetyConfig]):
    """Bumper/cliff safety and the velocity mux. Critical: if it dies, the daemon stops the
    base.

    Reads ``cmd_vel``, ``bumper``, ``odom`` (latest), ``map`` (latest). Publishes
    ``base_cmd``, ``safety``.
    """

    name = "safety"
    section = "nav.safety"
    heartbeat_s = 1.0
    """Twenty mux periods at the default rate: a stuck mux makes the daemon unhealthy."""

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.mux = Mux.from_config(self.config)
        self.latch = SafetyLatch(self.config)
        self.guards = robot.nav.guards
        self.inflated: InflatedMap | None = None
        self.guard_reason = ""
        """Why the guards hold teleop's motion now ("" while they do not)."""
        self._bus: Bus | None = None
        self._odom: Odometry | None = None
        self._guard_log = Throttle(GUARD_LOG_S)
        self._log: Any = None

    async def run(self, ctx: PluginContext) -> None:
        self._bus = ctx.bus
        bumpers = ctx.bus.subscribe(BUMPER, "queue", maxsize=256, name="safety.bumper")
        commands = ctx.bus.subscribe(CMD_VEL, "queue", maxsize=64, name="safety.cmd_vel")
        odom = ctx.bus.subscribe(ODOM, "latest", name="safety.odom", replay_latest=True)
        maps = ctx.bus.subscribe(MAP_TOPIC, "latest", name="safety.map", replay_latest=True)
        self._log = ctx.log
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._bumper_loop(ctx, bumpers), name="safety.bumper")
                tg.create_task(self._command_loop(commands), name="safety.cmd_vel")
                tg.create_task(self._odom_loop(odom), name="safety.odom")
                tg.create_task(self._map_loop(ctx, maps), name="safety.map")
                tg.create_task(self._tick_loop(ctx), name="safety.tick")
        finally:
            for sub in (bumpers, commands, odom, maps):
                sub.close()
            self._publish(VelocityCommand.stop(time.monotonic()))

    def _publish(self, cmd: VelocityCommand) -> None:
        if self._bus is not None:
            self._bus.publish(BASE_CMD, cmd)

    def _fresh_odom(self, now: float) -> Pose2D | None:
        """The odometry pose, if recent enough to measure a back-off on (else None: the
        back-off then reverses for its nominal time only, not blindly up to three times it)."""
        odom = self._odom
        if odom is None or now - odom.stamp > self.config.odom_timeout_s:
            return None
        return odom.pose

    def _output(self, now: float) -> None:
        """Publish what the base should do now."""
        odom = self._fresh_odom(now)
        before = self.latch.state
        override, events = self.latch.command(now, odom)
        if self.latch.state is not before:
            self.mux.clear()
        for event in events:
            self._report(event)
        if override is not None:
            self._publish(override)
            return
        winner = self.mux.winner(now)
        if winner is None:
            self._publish(VelocityCommand.stop(now, VelocitySource.CONTROLLER))
        else:
            self._publish(self._guarded(winner, now))

    def _guarded(self, cmd: VelocityCommand, now: float) -> VelocityCommand:
        """A teleop command as the obstacle guards let it go: its translation held while
        they object (turning stays), reported once per hold."""
        if cmd.source is not VelocitySource.TELEOP or self._bus is None:
            return cmd
        reason = ""
        if cmd.v != 0.0:
            base_in_map = None
            frames = self._bus.latest(FRAMES)
            if frames is not None:
                try:
                    base_in_map = frames.tree.lookup(MAP, BASE_LINK)
                except FrameError:
                    base_in_map = None
            scan = self._bus.latest(SCAN)
            reason = motion_blocked(cmd.v, scan, now, self.inflated, base_in_map, self.guards)
        if reason != self.guard_reason:
            kind = reason.partition(":")[0]
            if reason:
                held = self._guard_log.allow(kind)
                if held is not None and self._log is not None:
                    self._log.warning("teleop held", reason=reason, suppressed=held)
                self._report(SafetyEvent(now, "guard", f"teleop held: {reason}"))
            else:
                self._report(SafetyEvent(now, "guard", "teleop free", False))
            self.guard_reason = reason
        if not reason:
            return cmd
        return VelocityCommand(cmd.stamp, 0.0, cmd.omega, cmd.source)

    def _report(self, event: SafetyEvent) -> None:
        if self._bus is not None:
            self._bus.publish(SAFETY, event)

    async def _bumper_loop(self, ctx: PluginContext, sub: Subscription[Bumper]) -> None:
        async for msg in sub:
            now = time.monotonic()
            odom = self._fresh_odom(now)
            before = self.latch.state
            events = self.latch.on_bumper(msg, now, odom)
            if self.latch.state is not before:
                # Nothing commanded before or during a hazard may resume after it.
                self.mux.clear()
                self._output(now)  # the override leaves with this very packet
            for event in events:
                ctx.log.warning("safety", kind=event.kind, detail=event.detail, active=event.active)
                self._report(event)

    async def _command_loop(self, sub: Subscription[VelocityCommand]) -> None:
        async for cmd in sub:
            now = time.monotonic()
            self.mux.offer(cmd, now)
            if self.latch.state is Hazard.CLEAR and self.mux.winner(now) is cmd:
                self._publish(self._guarded(cmd, now))

    async def _map_loop(self, ctx: PluginContext, maps: Subscription[OccupancyGrid]) -> None:
        """Pretreat each new map version for the teleop guard, off the loop (Fig. 3.6)."""
        async for grid in maps:
            if self.inflated is None or grid.version != self.inflated.version:
                self.inflated = await ctx.in_thread(pretreat, grid, self.guards)

    async def _odom_loop(self, sub: Subscription[Odometry]) -> None:
        async for msg in sub:
            self._odom = msg

    async def _tick_loop(self, ctx: PluginContext) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.mux_rate_hz
        deadline = loop.time()
        while True:
            ctx.beat()
            self._output(time.monotonic())
            deadline += period
            delay = deadline - loop.time()
            if delay < 0.0:  # fell behind (loop starved): do not burst to catch up
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(delay)
