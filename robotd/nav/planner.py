"""Goal sequencing and simple circumvention (the report's send_goal node, §3.2.2 and §3.2.4).

The plan is ``nav.goals`` ((d, θ°) in order) or, failing that, one full circle in
``nav.circle_steps`` steps at the radius where the robot stands when the centre becomes
known. A goal from anyone else (``robotd ctl goal``) replaces the plan.

When navigation reports BLOCKED on the current goal, the planner detours (§3.2.2, last
paragraph: "decreasing or increasing the distance towards the center and then continuing
the movement along the circle"): change radius by ``circumvent_offset`` (inwards first when
there is room) from where the robot was blocked, travel ``circumvent_pass`` metres of arc
the goal's way round, come back to the goal's radius, then resume the goal. If a detour is
blocked too, the other side is tried; if both are, the planner gives up on that goal and
waits for the operator.

:class:`Planner` is pure; :class:`PlannerPlugin` wires it to the bus.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Any

from robotd.bus import Subscription
from robotd.config import RobotConfig
from robotd.frames import CENTER, DEPART, FrameError, FrameTree, wrap_angle
from robotd.messages import (
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    PLAN,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    PlanProgress,
)
from robotd.nav.controller import remaining_angle
from robotd.nav.plugin import observe_tree
from robotd.plugins import Plugin, PluginContext


@dataclass(frozen=True, slots=True)
class Waypoint:
    d: float
    theta: float
    direction: int = 0


@dataclass
class Planner:
    """The plan and the detour around an obstacle, driven by NavStatus messages."""

    offset: float
    pass_arc: float
    min_d: float
    plan: list[Waypoint] = field(default_factory=list)
    index: int = 0
    detour: list[Waypoint] = field(default_factory=list)
    side: int = 0
    """Side of the detour in progress: −1 inwards, +1 outwards, 0 none."""
    tried: set[int] = field(default_factory=set)
    base_d: float = 0.0
    """Radius where the robot was first blocked on the current goal."""
    current_id: int = 0
    issued: set[int] = field(default_factory=set)
    next_id: int = 1
    gave_up: str = ""

    def set_plan(self, plan: list[Waypoint], now: float) -> NavGoal | None:
        self.plan, self.index = list(plan), 0
        self._reset_detour()
        self.gave_up = ""
        return self._issue(now)

    def adopt(self, goal: NavGoal) -> None:
        """A goal someone else sent: it becomes the whole plan (already on its way)."""
        self.plan = [Waypoint(goal.d, goal.theta, goal.direction)]
        self.index = 0
        self._reset_detour()
        self.gave_up = ""
        self.current_id = goal.goal_id

    def clear(self) -> None:
        self.plan, self.index = [], 0
        self._reset_detour()
        self.current_id = 0

    def _reset_detour(self) -> None:
        self.detour, self.side, self.tried = [], 0, set()

    def _target(self) -> Waypoint | None:
        if self.detour:
            return self.detour[0]
        return self.plan[self.index] if self.index < len(self.plan) else None

    def _issue(self, now: float) -> NavGoal | None:
        target = self._target()
        if target is None:
            self.current_id = 0
            return None
        goal_id = self.next_id
        self.next_id += 1
        self.issued.add(goal_id)
        self.current_id = goal_id
        return NavGoal(now, target.d, target.theta, None, target.direction, goal_id)

    def on_status(self, status: NavStatus) -> NavGoal | None:
        """The next goal to send, if this status ends the current one."""
        if self.current_id == 0 or status.goal_id != self.current_id:
            return None
        if status.state is NavState.REACHED:
            if self.detour:
                self.detour.pop(0)
                if not self.detour:
                    self.side, self.tried = 0, set()
            else:
                self.index += 1
            return self._issue(status.stamp)
        if status.state is NavState.BLOCKED:
            return self._circumvent(status)
        return None

    def _circumvent(self, status: NavStatus) -> NavGoal | None:
        goal = self.plan[self.index] if self.index < len(self.plan) else None
        if goal is None or status.reason.startswith("invalid goal") or math.isnan(status.d):
            self._give_up(status.reason)
            return None
        if self.side:
            self.tried.add(self.side)
        else:
            self.base_d = status.d  # both sides step off from where the robot was blocked
        sides = [-1, 1] if self.base_d - self.offset > self.min_d else [1]
        untried = [s for s in sides if s not in self.tried]
        if not untried:
            self._give_up(status.reason)
            return None
        side = untried[0]
        # The detour starts from where the robot is now, but always returns to the goal's radius.
        short = remaining_angle(status.theta, goal.theta, 0)
        direction = goal.direction or (1 if short >= 0.0 else -1)
        rest = remaining_angle(status.theta, goal.theta, direction)
        d_off = self.base_d + side * self.offset
        arc = min(abs(rest), self.pass_arc / d_off)
        theta_pass = wrap_angle(status.theta + direction * arc)
        self.side = side
        self.detour = [
            Waypoint(d_off, status.theta, 0),
            Waypoint(d_off, theta_pass, direction),
            Waypoint(goal.d, theta_pass, 0),
        ]
        return self._issue(status.stamp)

    def rebase(self, delta: float, now: float) -> NavGoal | None:
        """The depart point moved by ``delta`` about the centre (the common depart adopted
        after a merge, §3.2.4): re-express every waypoint so it keeps its place, and
        re-issue the goal under way."""
        self.plan = [Waypoint(w.d, wrap_angle(w.theta - delta), w.direction) for w in self.plan]
        self.detour = [Waypoint(w.d, wrap_angle(w.theta - delta), w.direction) for w in self.detour]
        return self._issue(now) if self.current_id else None

    def _give_up(self, reason: str) -> None:
        self.gave_up = reason
        self._reset_detour()
        self.current_id = 0
        return


def depart_bearing_of(tree: FrameTree) -> float | None:
    """Bearing of the depart point about the centre (where θ = 0 lies)."""
    try:
        depart = tree.lookup(CENTER, DEPART)
    except FrameError:
        return None
    return math.atan2(depart.y, depart.x)


def plan_from_config(robot: RobotConfig, d0: float, theta0: float) -> list[Waypoint]:
    """``nav.goals`` in order, else one full counter-clockwise circle in ``circle_steps``."""
    nav = robot.nav
    if nav.goals:
        return [Waypoint(d, math.radians(theta_deg), 0) for d, theta_deg in nav.goals]
    n = nav.circle_steps
    return [Waypoint(d0, wrap_angle(theta0 + 2.0 * math.pi * k / n), 1) for k in range(1, n + 1)]


class PlannerPlugin(Plugin):
    name = "planner"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        nav = robot.nav
        self.planner = Planner(
            nav.circumvent_offset, nav.circumvent_pass, 2.0 * nav.guards.robot_radius
        )
        self.started = False
        self._progress: tuple[int, int, str] = (0, 0, "")

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        status = bus.subscribe(NAV_STATUS, "queue", maxsize=64, name="planner.status")
        goals = bus.subscribe(NAV_GOAL, "queue", maxsize=16, name="planner.goal")
        stops = bus.subscribe(NAV_STOP, "queue", maxsize=16, name="planner.stop")
        frames = bus.subscribe(FRAMES, "latest", name="planner.frames", replay_latest=True)
        subs: tuple[Subscription[Any], ...] = (status, goals, stops, frames)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._start_loop(ctx, frames), name="planner.start")
                tg.create_task(self._status_loop(ctx, status), name="planner.status")
                tg.create_task(self._goal_loop(ctx, goals), name="planner.goal")
                tg.create_task(self._stop_loop(ctx, stops), name="planner.stop")
        finally:
            for sub in subs:
                sub.close()

    def _send(self, ctx: PluginContext, goal: NavGoal | None) -> None:
        planner = self.planner
        progress = (planner.index, len(planner.plan), planner.gave_up)
        if progress != self._progress:
            self._progress = progress
            ctx.bus.publish(PLAN, PlanProgress(time.monotonic(), *progress))
        if goal is not None:
            ctx.log.info(
                "next goal",
                goal_id=goal.goal_id,
                d=round(goal.d, 3),
                theta_deg=round(math.degrees(goal.theta), 1),
                detour=self.planner.side,
            )
            ctx.bus.publish(NAV_GOAL, goal)
        elif self.planner.gave_up:
            ctx.log.warning("cannot get around the obstacle", reason=self.planner.gave_up)

    async def _start_loop(self, ctx: PluginContext, frames: Subscription[Frames]) -> None:
        """Start the configured plan once the centre is known, then keep the plan's places
        when the depart point changes."""
        robot = self.robot
        depart_bearing: float | None = None
        async for msg in frames:
            obs = observe_tree(msg.tree)
            if obs is None:
                continue
            bearing = depart_bearing_of(msg.tree)
            if depart_bearing is not None and bearing is not None:
                delta = wrap_angle(bearing - depart_bearing)
                if abs(delta) > 1e-9:
                    ctx.log.info("depart point moved", delta_deg=round(math.degrees(delta), 2))
                    self._send(ctx, self.planner.rebase(delta, time.monotonic()))
            depart_bearing = bearing
            if not self.started and (robot.nav.goals or robot.nav.circle_steps):
                self.started = True
                plan = plan_from_config(robot, obs.d, obs.theta)
                ctx.log.info("plan", goals=len(plan))
                self._send(ctx, self.planner.set_plan(plan, time.monotonic()))

    async def _status_loop(self, ctx: PluginContext, sub: Subscription[NavStatus]) -> None:
        async for status in sub:
            self._send(ctx, self.planner.on_status(status))

    async def _goal_loop(self, ctx: PluginContext, sub: Subscription[NavGoal]) -> None:
        async for goal in sub:
            if goal.goal_id not in self.planner.issued:
                ctx.log.info("operator goal replaces the plan", goal_id=goal.goal_id)
                self.started = True
                self.planner.adopt(goal)

    async def _stop_loop(self, ctx: PluginContext, sub: Subscription[NavStop]) -> None:
        async for _stop in sub:
            self.started = True
            self.planner.clear()
