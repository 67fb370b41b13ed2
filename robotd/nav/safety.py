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

:class:`Mux` and :class:`SafetyLatch` are pure; :class:`SafetyPlugin` wires them to the bus.
"""

from __future__ import annotations

import asyncio
import enum
import math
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
from robotd.plugins import Plugin, PluginContext

GUARD_LOG_S = 60.0
"""A teleop command held by the guards is logged once per this (with the count)."""


class Mux:
    """Priority mux: the freshest command of the highest-priority source not timed out."""

    def __init__(self, timeouts: dict[VelocitySource, float]) -> None:
        self.timeouts = timeouts
        self._last: dict[VelocitySource, tuple[float, VelocityCommand]] = {}

    @classmethod
    def from_config(cls, cfg: SafetyConfig) -> Mux:
        return cls(
            {
                VelocitySource.SAFETY: cfg.safety_timeout_s,
                VelocitySource.TELEOP: cfg.teleop_timeout_s,
                VelocitySource.CONTROLLER: cfg.controller_timeout_s,
            }
        )

    def offer(self, cmd: VelocityCommand, now: float) -> None:
        """Record ``cmd``, received at ``now`` (arrival time: stamps of other clocks lie)."""
        if math.isfinite(cmd.v) and math.isfinite(cmd.omega):
            self._last[cmd.source] = (now, cmd)

    def clear(self) -> None:
        """Forget every command (a hazard began: nothing from before it may resume)."""
        self._last.clear()

    def winner(self, now: float) -> VelocityCommand | None:
        for source in sorted(self._last, reverse=True):
            received, cmd = self._last[source]
            if now - received <= self.timeouts.get(source, 0.0):
                return cmd
        return None


class Hazard(enum.Enum):
    CLEAR = "clear"
    BACKOFF = "backoff"
    """Bumper pressed: stopped, then reversing."""
    HOLD = "hold"
    """Bumper still pressed after the back-off: stay stopped."""
    FLOOR = "floor"
    """Cliff or wheel drop: stopped while it lasts."""


class SafetyLatch:
    """The bumper/cliff/wheel-drop state machine. Pure: times and poses come in as arguments.

    Back-off: one stop at the press, then ``−backoff_speed`` until odometry shows
    ``backoff_distance`` travelled (or, without odometry, the time it takes at that speed;
    with odometry, at most three times that, for a base that does not move).
    """

    def __init__(self, cfg: SafetyConfig) -> None:
        self.config = cfg
        self.state = Hazard.CLEAR
        self._since = 0.0
        self._start_pose: Pose2D | None = None
        self._stopped_once = False
        self._pressed = False

    def _nominal_s(self) -> float:
        return self.config.backoff_distance / self.config.backoff_speed

    def on_bumper(self, msg: Bumper, now: float, odom: Pose2D | None) -> list[SafetyEvent]:
        """Update from one feedback packet; the events to publish."""
        events: list[SafetyEvent] = []
        self._pressed = msg.pressed
        floor = bool(msg.cliff or msg.wheel_drop)
        if floor and self.state is not Hazard.FLOOR:
            self.state = Hazard.FLOOR
            detail = _describe(msg)
            events.append(SafetyEvent(now, "cliff" if msg.cliff else "wheel_drop", detail))
        elif not floor and self.state is Hazard.FLOOR:
            self.state = Hazard.CLEAR
            events.append(SafetyEvent(now, "floor", "cliff and wheel drop cleared", False))
        if self.state is Hazard.FLOOR:
            return events
        if msg.pressed and self.state is Hazard.CLEAR:
            self.state = Hazard.BACKOFF
            self._since = now
            self._start_pose = odom
            self._stopped_once = False
            events.append(
                SafetyEvent(
                    now,
                    "bumper",
                    f"{_describe(msg)}: stop, back off {self.config.backoff_distance:.2f} m",
                )
            )
        elif not msg.pressed and self.state is Hazard.HOLD:
            self.state = Hazard.CLEAR
            events.append(SafetyEvent(now, "bumper", "released", False))
        return events

    def command(
        self, now: float, odom: Pose2D | None
    ) -> tuple[VelocityCommand | None, list[SafetyEvent]]:
        """The override for this instant (None: let the mux decide) and any events."""
        if self.state in (Hazard.FLOOR, Hazard.HOLD):
            return VelocityCommand.stop(now), []
        if self.state is not Hazard.BACKOFF:
            return None, []
        if not self._stopped_once:
            self._stopped_once = True
            return VelocityCommand.stop(now), []
        elapsed = now - self._since
        if self._start_pose is not None and odom is not None:
            moved = math.hypot(odom.x - self._start_pose.x, odom.y - self._start_pose.y)
            done = moved >= self.config.backoff_distance or elapsed >= 3.0 * self._nominal_s()
        else:
            moved = self.config.backoff_speed * elapsed
            done = elapsed >= self._nominal_s()
        if not done:
            return VelocityCommand(now, -self.config.backoff_speed, 0.0, VelocitySource.SAFETY), []
        self.state = Hazard.HOLD if self._pressed else Hazard.CLEAR
        event = SafetyEvent(now, "bumper", f"backed off {moved:.2f} m, stopped", self._pressed)
        return VelocityCommand.stop(now), [event]


def _describe(msg: Bumper) -> str:
    parts = []
    if msg.bumper:
        parts.append(f"bumper {msg.bumper!r}")
    if msg.cliff:
        parts.append(f"cliff {msg.cliff!r}")
    if msg.wheel_drop:
        parts.append(f"wheel drop {msg.wheel_drop!r}")
    return ", ".join(parts) or "none"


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
