"""The navigation plugin (the report's circular_nav node, §3.2.4): controller + guards.

It ticks at ``nav.controller.rate_hz`` on the latest frame tree, steps the pure controller
towards the current NAV_GOAL, vetoes motion the guards object to, and publishes CMD_VEL
(source CONTROLLER) and NAV_STATUS every tick. Nothing in a tick waits: the map guard's
pretreatment runs in a thread whenever the map's version changes, and the tick uses the
last finished one.

Every velocity it sends, turning in place included, depends on the pose, the scan and the
odometry, so none is sent while any of them is older than its timeout: the robot holds
still and WAITS, goal kept, and goes on once they are fresh again. Blindness is not an
obstacle (issue 13: a robot whose lidar was unplugged spun 441° turning towards the centre
on a frozen pose, and the planner began a detour).

It WAITS, too, for merged peers on its way (robotd/nav/traffic.py): it follows the robot
ahead at a spacing, joins a circle only where it is clear, and a lidar guard tripped by a
known robot is a wait, not an obstacle to detour around.

When a guard or the safety layer stops the robot, the goal is dropped (the planner decides
what to do), and the robot turns tangential with the camera on the centre (§3.2.2).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

from robotd.bus import Subscription
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, CENTER, MAP, FrameError
from robotd.log import Throttle
from robotd.messages import (
    CMD_VEL,
    FRAMES,
    MERGE,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    ODOM,
    PEER_STATE,
    POSE,
    SAFETY,
    SCAN,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    OccupancyGrid,
    PeerState,
    SafetyEvent,
    Scan,
    VelocityCommand,
    VelocitySource,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav import controller
from robotd.nav.config import ControllerConfig, GuardsConfig, NavConfig
from robotd.nav.controller import ControllerState, Observation, Phase, Target
from robotd.nav.obstacles import (
    InflatedMap,
    blocking_points,
    motion_blocked,
    obstacle_side,
    pretreat,
)
from robotd.nav.traffic import (
    FREE,
    Motion,
    PeerFix,
    PeerTrack,
    TrafficParams,
    counted,
    explains,
    gives_way,
    yield_to,
)
from robotd.plugins import Plugin, PluginContext

MAX_GOAL_D = 50.0
"""Farther goals are refused as garbage."""
STOPPING_EVENTS = frozenset({"bumper", "cliff", "wheel_drop"})
LOG_PERIOD_S = 60.0
"""A wait or a block of one kind is logged at most once per this period (with the count)."""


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


def stale_input(
    now: float,
    scan: Scan | None,
    pose_age: float,
    odom_age: float,
    cfg: ControllerConfig,
    guards: GuardsConfig,
) -> str:
    """Why no velocity may be sent now, as "kind: detail", or "" when every input it
    depends on is fresh: the scan (time since its revolution ended), the pose (SLAM's pose
    and the frame tree built on it), the odometry."""
    if scan is None:
        return "blind: no scan yet"
    silent = now - (scan.stamp + scan.scan_time)
    if silent > guards.scan_timeout_s:
        return f"blind: no scan for {silent:.1f} s"
    if pose_age > cfg.pose_timeout_s:
        return f"pose: none for {pose_age:.1f} s" if math.isfinite(pose_age) else "pose: none yet"
    if odom_age > cfg.odom_timeout_s:
        return (
            f"odometry: none for {odom_age:.1f} s"
            if math.isfinite(odom_age)
            else "odometry: none yet"
        )
    return ""


def reason_kind(reason: str) -> str:
    """The condition a status reason names ("blind", "robot", "lidar" ...)."""
    return reason.partition(":")[0]


def motion_of(
    state: ControllerState, obs: Observation, center_base_xy: tuple[float, float]
) -> Motion | None:
    """What the controller is about to do, for the traffic rules (None: it does not
    translate, it only turns)."""
    target = state.target
    x, y = center_base_xy
    if target is None:
        return None
    if state.phase is Phase.CIRCLE:
        return Motion(x, y, False, state.direction, obs.d * abs(state.rest))
    if state.phase is Phase.RADIUS:
        return Motion(x, y, True, -1 if state.inwards else 1, abs(target.d - obs.d))
    return None


class NavPlugin(Plugin[NavConfig]):
    """The 10 Hz circular controller (eqs. 3.1-3.8) and its obstacle guards.

    Reads ``frames``, ``map``, ``nav_goal``, ``nav_stop``, ``peer_state``, ``safety``; the
    latest ``scan``, ``pose``, ``odom``, ``merge``. Publishes ``cmd_vel``, ``nav_status``.
    """

    name = "nav"
    section = "nav"
    heartbeat_s = 1.0
    """Ten control periods at the default rate: a stuck controller makes the daemon unhealthy."""

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg = self.config.controller
        self.guards = self.config.guards
        self.traffic = TrafficParams.from_config(self.config)
        self.state: ControllerState = controller.stop()
        self.goal_id = 0
        self.pending: NavGoal | None = None
        self.blocked = ""
        """Why the robot stopped (guard, safety, refused goal); "" while it may move."""
        self.obstacle_side = 0
        """Where what blocked it lies (NavStatus.obstacle_side)."""
        self.stopped = False
        self.inflated: InflatedMap | None = None
        self.frames: Frames | None = None
        self.frames_rx = -math.inf
        self.scan: Scan | None = None
        self.pose_stamp = -math.inf
        self.odom_stamp = -math.inf
        self.tracks: dict[str, PeerTrack] = {}
        """Every peer's reports (positions in its own centre frame)."""
        self.merged: dict[str, float] = {}
        """The merge in use: each merged peer's rotation into our centre frame."""
        self._condition = ""
        self._throttle = Throttle(LOG_PERIOD_S)

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        frames = bus.subscribe(FRAMES, "latest", name="nav.frames", replay_latest=True)
        goals = bus.subscribe(NAV_GOAL, "queue", maxsize=16, name="nav.goal")
        stops = bus.subscribe(NAV_STOP, "queue", maxsize=16, name="nav.stop")
        safety = bus.subscribe(SAFETY, "queue", maxsize=64, name="nav.safety")
        maps = bus.subscribe(MAP_TOPIC, "latest", name="nav.map", replay_latest=True)
        peers = bus.subscribe(PEER_STATE, "queue", maxsize=64, name="nav.peers")
        subs: tuple[Subscription[Any], ...] = (frames, goals, stops, safety, maps, peers)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._map_loop(ctx, maps), name="nav.map")
                tg.create_task(
                    self._tick_loop(ctx, frames, goals, stops, safety, peers), name="nav.tick"
                )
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
        peers: Subscription[PeerState],
    ) -> None:
        loop = asyncio.get_running_loop()
        bus = ctx.bus
        period = 1.0 / self.cfg.rate_hz
        deadline = loop.time()
        last = time.monotonic() - period
        while True:
            ctx.beat()
            now = time.monotonic()
            while (f := frames.get_nowait()) is not None:
                self.frames, self.frames_rx = f, now
            while (peer := peers.get_nowait()) is not None:
                self.on_peer(peer)
            while (stop := stops.get_nowait()) is not None:
                self._on_stop(ctx, stop)
            while (event := safety.get_nowait()) is not None:
                self._on_safety(ctx, event)
            while (goal := goals.get_nowait()) is not None:
                self._on_goal(ctx, goal)
            self.scan = bus.latest(SCAN)
            pose, odom, merge = bus.latest(POSE), bus.latest(ODOM), bus.latest(MERGE)
            self.pose_stamp = pose.stamp if pose is not None else -math.inf
            self.odom_stamp = odom.stamp if odom is not None else -math.inf
            if merge is not None and merge.current is not None:
                self.merged = merge.current
            cmd, status = self.tick(now, min(max(now - last, 0.0), 5.0 * period))
            last = now
            bus.publish(CMD_VEL, cmd)
            bus.publish(NAV_STATUS, status)
            self._log_condition(ctx, status)
            deadline += period
            delay = deadline - loop.time()
            if delay < 0.0:  # the loop was starved: skip the missed ticks, do not burst
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(delay)

    def _log_condition(self, ctx: PluginContext, status: NavStatus) -> None:
        """One line when the robot starts waiting or is blocked, per kind at most one per
        LOG_PERIOD_S with the count held back; the end of a wait at debug."""
        waiting = status.state in (NavState.WAITING, NavState.BLOCKED)
        condition = f"{status.state.value}:{reason_kind(status.reason)}" if waiting else ""
        if condition == self._condition:
            return
        if self._condition:
            ctx.log.debug("going on", after=self._condition)
        self._condition = condition
        if not condition:
            return
        held = self._throttle.allow(condition)
        if held is not None:
            log = ctx.log.warning if condition.endswith(":blind") else ctx.log.info
            log(status.state.value, reason=status.reason, goal_id=status.goal_id, suppressed=held)

    # -- inputs ------------------------------------------------------------------------
    def on_peer(self, peer: PeerState) -> None:
        """A peer's report: its position in its own centre frame, for the traffic rules."""
        if peer.pose is None:
            return
        track = self.tracks.get(peer.name)
        if track is None:
            self.tracks[peer.name] = PeerTrack.first(peer.received, peer.pose.x, peer.pose.y)
        else:
            track.report(peer.received, peer.pose.x, peer.pose.y, self.traffic.still_m)

    def peer_fixes(self, now: float) -> list[PeerFix]:
        """The merged peers where they were last seen, in our centre frame."""
        return [
            track.fix(name, now, self.merged[name])
            for name, track in sorted(self.tracks.items())
            if name in self.merged
        ]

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
        ctx.log.debug(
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

    def _block(self, reason: str, side: int = 0) -> None:
        self.blocked, self.obstacle_side = reason, side
        self.pending = None
        self.state = controller.stop()

    # -- one control period --------------------------------------------------------------
    def tick(self, now: float, dt: float) -> tuple[VelocityCommand, NavStatus]:
        """Velocities and status for this period (pure but for the plugin's own state)."""
        obs = controller.observe_tree(self.frames.tree) if self.frames is not None else None
        d = obs.d if obs is not None else math.nan
        theta = obs.theta if obs is not None else math.nan

        def out(
            v: float, omega: float, state: NavState, reason: str = ""
        ) -> tuple[VelocityCommand, NavStatus]:
            side = self.obstacle_side if state is NavState.BLOCKED else 0
            return (
                VelocityCommand(now, v, omega, VelocitySource.CONTROLLER),
                NavStatus(now, state, d, theta, self.goal_id, reason, side),
            )

        if obs is None or self.frames is None:
            waiting = self.pending is not None or self.state.target is not None
            state = NavState.WAITING if waiting else NavState.IDLE
            return out(0.0, 0.0, NavState.STOPPED if self.stopped else state, "no centre/pose yet")
        if self.pending is not None:
            goal, self.pending = self.pending, None
            self.state = controller.start(
                self.cfg,
                Target(goal.d, goal.theta, goal.speed, goal.direction, goal.depart_bearing),
                obs,
            )
        if self.state.target is None and not self.blocked:
            return out(0.0, 0.0, NavState.STOPPED if self.stopped else NavState.IDLE)
        pose_age = now - min(self.pose_stamp, self.frames_rx)
        stale = stale_input(now, self.scan, pose_age, now - self.odom_stamp, self.cfg, self.guards)
        if self.blocked:
            if stale:
                return out(0.0, 0.0, NavState.BLOCKED, self.blocked)
            omega, _ = controller.turn_to_center(self.cfg, obs)
            return out(0.0, omega, NavState.BLOCKED, self.blocked)
        if stale:
            return out(0.0, 0.0, NavState.WAITING, stale)
        try:
            center_base = self.frames.tree.lookup(CENTER, BASE_LINK)
        except FrameError:  # pragma: no cover - observe_tree found it
            return out(0.0, 0.0, NavState.WAITING, "no centre/pose yet")
        peers = counted(self.peer_fixes(now), self.traffic)
        motion = motion_of(self.state, obs, (center_base.x, center_base.y))
        way = yield_to(motion, peers, self.traffic, self.robot.name) if motion else FREE
        if way.give_way:
            return self._blocked_out(out, obs, f"robot: giving way to {way.peer}")
        if way.limit < self.cfg.min_speed:
            return out(0.0, 0.0, NavState.WAITING, f"robot: waiting for {way.peer}")
        cmd = controller.step(self.cfg, self.state, obs, dt, way.limit)
        if cmd.phase is Phase.REACHED:
            self.state = cmd.state
            return out(0.0, 0.0, NavState.REACHED)
        reason = self._guard(cmd.v, now)
        side = 0
        if reason_kind(reason) == "lidar" and motion is not None and self.scan is not None:
            # What the guard saw, if it is all known robots, is traffic: wait, do not detour.
            seen = blocking_points(self.scan, math.copysign(1.0, cmd.v), self.guards)
            seen_in_center = center_base.apply(seen)
            name = explains(seen_in_center, peers, self.traffic)
            if name:
                peer = next(p for p in peers if p.name == name)
                if gives_way(motion, peer, self.traffic, self.robot.name):
                    return self._blocked_out(out, obs, f"robot: giving way to {name}")
                return out(0.0, 0.0, NavState.WAITING, f"robot: {name} ahead ({reason})")
            side = obstacle_side(seen_in_center, center_base.x, center_base.y)
        if reason:
            return self._blocked_out(out, obs, reason, side)
        self.state = cmd.state
        return out(cmd.v, cmd.omega, NavState.MOVING, cmd.phase.value)

    def _blocked_out(
        self,
        out: Callable[[float, float, NavState, str], tuple[VelocityCommand, NavStatus]],
        obs: Observation,
        reason: str,
        side: int = 0,
    ) -> tuple[VelocityCommand, NavStatus]:
        self._block(reason, side)
        omega, _ = controller.turn_to_center(self.cfg, obs)
        return out(0.0, omega, NavState.BLOCKED, reason)

    def _guard(self, v: float, now: float) -> str:
        """Why the motion must not go on, or "" (§3.2.2): the one guard, which the mux also
        applies to teleop (robotd/nav/obstacles.motion_blocked)."""
        base_in_map = None
        if self.frames is not None:
            try:
                base_in_map = self.frames.tree.lookup(MAP, BASE_LINK)
            except FrameError:
                base_in_map = None
        return motion_blocked(v, self.scan, now, self.inflated, base_in_map, self.guards)
