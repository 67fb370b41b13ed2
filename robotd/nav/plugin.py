"""The navigation plugin (the report's circular_nav node, §3.2.4): controller + guards.

It ticks at ``nav.controller.rate_hz`` on the latest frame tree, steps the pure controller
towards the current NAV_GOAL, vetoes motion the guards object to, and publishes CMD_VEL
(source CONTROLLER) and NAV_STATUS every tick. Nothing in a tick waits: the map guard's
pretreatment runs in a thread whenever the map's version changes, and the tick uses the
last finished one.

When a guard or the safety layer stops the robot, the goal is dropped (the planner decides
what to do), and the robot turns tangential with the camera on the centre (§3.2.2).
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

from robotd.bus import Subscription
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameError, FrameTree
from robotd.messages import (
    CMD_VEL,
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    SAFETY,
    SCAN,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    OccupancyGrid,
    SafetyEvent,
    Scan,
    VelocityCommand,
    VelocitySource,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav import controller
from robotd.nav.controller import ControllerState, Observation, Phase, Target
from robotd.nav.obstacles import InflatedMap, motion_blocked, pretreat
from robotd.plugins import Plugin, PluginContext

MAX_GOAL_D = 50.0
"""Farther goals are refused as garbage."""
STOPPING_EVENTS = frozenset({"bumper", "cliff", "wheel_drop"})


def goal_problem(goal: NavGoal, min_d: float, max_speed: float) -> str:
    """Why a goal cannot be used, or "" if it can."""
    if not (math.isfinite(goal.d) and math.isfinite(goal.theta)):
        return "goal is not finite"
    if not min_d < goal.d <= MAX_GOAL_D:
        return f"goal distance {goal.d:.3f} m outside ({min_d:.2f}, {MAX_GOAL_D:.0f}] m"
    if goal.direction not in (-1, 0, 1):
        return f"goal direction {goal.direction} not in -1, 0, 1"
    if goal.speed is not None and not (math.isfinite(goal.speed) and 0.0 < goal.speed <= max_speed):
        return f"goal speed {goal.speed} outside (0, {max_speed}] m/s"
    return ""


def observe_tree(tree: FrameTree) -> Observation | None:
    """The controller's observation from the frame tree, or None while the centre is unknown."""
    try:
        center_base = tree.lookup(CENTER, BASE_LINK)
        center_depart = tree.lookup(CENTER, DEPART)
    except FrameError:
        return None
    obs = controller.observe(center_base, center_depart)
    return obs if obs.d > 1e-3 else None


class NavPlugin(Plugin):
    name = "nav"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg = robot.nav.controller
        self.guards = robot.nav.guards
        self.state: ControllerState = controller.stop()
        self.goal_id = 0
        self.pending: NavGoal | None = None
        self.blocked = ""
        """Why the robot stopped (guard, safety, refused goal); "" while it may move."""
        self.stopped = False
        self.inflated: InflatedMap | None = None
        self.frames: Frames | None = None
        self.frames_rx = -math.inf
        self.moving_since: float | None = None
        self.pose_wait = False

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        frames = bus.subscribe(FRAMES, "latest", name="nav.frames", replay_latest=True)
        goals = bus.subscribe(NAV_GOAL, "queue", maxsize=16, name="nav.goal")
        stops = bus.subscribe(NAV_STOP, "queue", maxsize=16, name="nav.stop")
        safety = bus.subscribe(SAFETY, "queue", maxsize=64, name="nav.safety")
        maps = bus.subscribe(MAP_TOPIC, "latest", name="nav.map", replay_latest=True)
        subs: tuple[Subscription[Any], ...] = (frames, goals, stops, safety, maps)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._map_loop(ctx, maps), name="nav.map")
                tg.create_task(self._tick_loop(ctx, frames, goals, stops, safety), name="nav.tick")
        finally:
            for sub in subs:
                sub.close()

    async def _map_loop(self, ctx: PluginContext, maps: Subscription[OccupancyGrid]) -> None:
        """Pretreat each new map version off the loop; ``latest`` keeps only the newest."""
        async for grid in maps:
            if self.inflated is not None and grid.version == self.inflated.version:
                continue
            started = time.perf_counter()
            self.inflated = await ctx.in_thread(pretreat, grid, self.guards)
            ctx.log.debug(
                "map pretreated",
                version=grid.version,
                ms=round((time.perf_counter() - started) * 1000.0, 1),
            )

    async def _tick_loop(
        self,
        ctx: PluginContext,
        frames: Subscription[Frames],
        goals: Subscription[NavGoal],
        stops: Subscription[NavStop],
        safety: Subscription[SafetyEvent],
    ) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.rate_hz
        deadline = loop.time()
        last = time.monotonic() - period
        while True:
            now = time.monotonic()
            while (f := frames.get_nowait()) is not None:
                self.frames, self.frames_rx = f, now
                self.pose_wait = False
            while (stop := stops.get_nowait()) is not None:
                self._on_stop(ctx, stop)
            while (event := safety.get_nowait()) is not None:
                self._on_safety(ctx, event)
            while (goal := goals.get_nowait()) is not None:
                self._on_goal(ctx, goal)
            cmd, status = self.tick(
                now, min(max(now - last, 0.0), 5.0 * period), ctx.bus.latest(SCAN)
            )
            last = now
            ctx.bus.publish(CMD_VEL, cmd)
            ctx.bus.publish(NAV_STATUS, status)
            deadline += period
            delay = deadline - loop.time()
            if delay < 0.0:  # the loop was starved: skip the missed ticks, do not burst
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(delay)

    # -- inputs ------------------------------------------------------------------------
    def _on_goal(self, ctx: PluginContext, goal: NavGoal) -> None:
        problem = goal_problem(goal, self.guards.robot_radius, self.robot.devices.base.max_v)
        self.goal_id = goal.goal_id
        self.stopped = False
        if problem:
            ctx.log.warning("goal refused", goal_id=goal.goal_id, reason=problem)
            self.pending = None
            self.state = controller.stop()
            self.blocked = f"invalid goal: {problem}"
            return
        ctx.log.info(
            "goal",
            goal_id=goal.goal_id,
            d=round(goal.d, 3),
            theta_deg=round(math.degrees(goal.theta), 2),
            direction=goal.direction,
        )
        self.pending = goal
        self.blocked = ""

    def _on_stop(self, ctx: PluginContext, stop: NavStop) -> None:
        ctx.log.info("stop", reason=stop.reason)
        self.pending = None
        self.blocked = ""
        self.stopped = True
        self.state = controller.stop()

    def _on_safety(self, ctx: PluginContext, event: SafetyEvent) -> None:
        if event.active and event.kind in STOPPING_EVENTS and self.state.target is not None:
            self._block(f"safety: {event.kind} ({event.detail})")

    def _block(self, reason: str) -> None:
        self.blocked = reason
        self.pending = None
        self.state = controller.stop()

    # -- one control period --------------------------------------------------------------
    def tick(self, now: float, dt: float, scan: Scan | None) -> tuple[VelocityCommand, NavStatus]:
        """Velocities and status for this period (pure but for the plugin's own state)."""
        obs = observe_tree(self.frames.tree) if self.frames is not None else None
        d = obs.d if obs is not None else math.nan
        theta = obs.theta if obs is not None else math.nan

        def out(
            v: float, omega: float, state: NavState, reason: str = ""
        ) -> tuple[VelocityCommand, NavStatus]:
            if v == 0.0:
                self.moving_since = None
            elif self.moving_since is None:
                self.moving_since = now
            return (
                VelocityCommand(now, v, omega, VelocitySource.CONTROLLER),
                NavStatus(now, state, d, theta, self.goal_id, reason),
            )

        if obs is None:
            waiting = self.pending is not None or self.state.target is not None
            state = NavState.MOVING if waiting else NavState.IDLE
            return out(0.0, 0.0, NavState.STOPPED if self.stopped else state, "no centre/pose yet")
        if self.pending is not None:
            goal, self.pending = self.pending, None
            self.state = controller.start(
                self.cfg, Target(goal.d, goal.theta, goal.speed, goal.direction), obs
            )
        if self.blocked:
            omega, _ = controller.turn_to_center(self.cfg, obs)
            return out(0.0, omega, NavState.BLOCKED, self.blocked)
        if self.state.target is None:
            return out(0.0, 0.0, NavState.STOPPED if self.stopped else NavState.IDLE)
        if self.pose_wait:
            return out(0.0, 0.0, NavState.MOVING, "waiting for a fresh pose")
        if self.moving_since is not None:
            age = now - max(self.frames_rx, self.moving_since)
            if age > self.cfg.pose_timeout_s:
                self.pose_wait = True
                return out(0.0, 0.0, NavState.MOVING, f"no pose for {age:.1f} s: waiting")
        cmd = controller.step(self.cfg, self.state, obs, dt)
        self.state = cmd.state
        if cmd.phase is Phase.REACHED:
            return out(0.0, 0.0, NavState.REACHED)
        reason = self._guard(cmd.v, scan, now)
        if reason:
            self._block(reason)
            omega, _ = controller.turn_to_center(self.cfg, obs)
            return out(0.0, omega, NavState.BLOCKED, reason)
        return out(cmd.v, cmd.omega, NavState.MOVING, cmd.phase.value)

    def _guard(self, v: float, scan: Scan | None, now: float) -> str:
        """Why the motion must not go on, or "" (§3.2.2)."""
        base_in_map = None
        if self.frames is not None:
            try:
                base_in_map = self.frames.tree.lookup(MAP, BASE_LINK)
            except FrameError:
                base_in_map = None
        return motion_blocked(v, scan, now, self.inflated, base_in_map, self.guards)
