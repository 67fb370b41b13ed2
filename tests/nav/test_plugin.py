"""The navigation plugin: ticks in a simulated closed loop, then wired on a real bus."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.daemon import Daemon, Health
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameTree, Pose2D, depart_pose
from robotd.messages import (
    BASE_CMD,
    CMD_VEL,
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    ODOM,
    POSE,
    SCAN,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    OccupancyGrid,
    Odometry,
    PeerState,
    PoseStamped,
    SafetyEvent,
    Scan,
    VelocityCommand,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav.plugin import NavPlugin
from robotd.nav.safety.plugin import SafetyPlugin
from robotd.plugins import PluginContext
from robotd.sim.unicycle import Unicycle, UnicycleNoise

CENTER_IN_MAP = (1.0, 0.5)
START = Pose2D(CENTER_IN_MAP[0] + 1.5, CENTER_IN_MAP[1], math.pi / 2)  # on the circle, tangential


def frames_for(base_in_map: Pose2D, stamp: float) -> Frames:
    """What the centre broadcaster publishes (edges map->center, center->depart, map->base)."""
    center = Pose2D(*CENTER_IN_MAP, 0.0)
    depart = depart_pose(center.inverse() @ START)
    tree = (
        FrameTree()
        .with_edge(MAP, CENTER, center)
        .with_edge(CENTER, DEPART, depart)
        .with_edge(MAP, BASE_LINK, base_in_map)
    )
    return Frames(stamp, tree)


def clear_scan(stamp: float, extra: Sequence[tuple[float, float]] = ()) -> Scan:
    n = 360
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    ranges = np.full(n, 3.0)
    for angle, r in extra:
        ranges[round((angle + math.pi) / (2 * math.pi) * n) % n] = r
    return Scan(stamp, angles, ranges, np.ones(n, bool), np.full(n, 40, np.uint8), 0.15, 12.0, 0.1)


class Loop:
    """Drives NavPlugin.tick with simulated time against a noisy unicycle."""

    def __init__(self, plugin: NavPlugin, ctx: PluginContext, seed: int = 0) -> None:
        self.plugin, self.ctx = plugin, ctx
        self.world = Unicycle(START, UnicycleNoise(), seed=seed)
        self.now = 1000.0
        self.scan_points: list[tuple[float, float]] = []
        self.publish_frames = True
        self.publish_scans = True
        self.publish_odom = True

    def goal(self, d: float, theta_deg: float, **kw: Any) -> None:
        self.plugin._on_goal(self.ctx, NavGoal(self.now, d, math.radians(theta_deg), **kw))

    def feed(self) -> None:
        """This period's inputs, as the bus would have them: a pose (FRAMES and POSE), a
        revolution that just ended, odometry."""
        if self.publish_frames:
            self.plugin.frames = frames_for(self.world.observed_pose(), self.now)
            self.plugin.frames_rx = self.plugin.pose_stamp = self.now
        if self.publish_scans:
            self.plugin.scan = clear_scan(self.now - 0.1, self.scan_points)
        if self.publish_odom:
            self.plugin.odom_stamp = self.now

    def step(self) -> tuple[VelocityCommand, NavStatus]:
        """One period: feed, tick, drive the world."""
        dt = 1.0 / self.plugin.cfg.rate_hz
        self.feed()
        cmd, status = self.plugin.tick(self.now, dt)
        self.world.drive(cmd.v, cmd.omega)
        self.now += dt
        self.world.advance(self.world.t + dt)
        return cmd, status

    def run(self, ticks: int, until: Callable[[NavStatus], bool] | None = None) -> NavStatus:
        status = None
        for _ in range(ticks):
            _, status = self.step()
            if until is not None and until(status):
                break
        assert status is not None
        return status


@pytest.fixture
def nav(robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]) -> Loop:
    robot = robot_config()
    return Loop(NavPlugin(robot), make_ctx(robot, "nav"))


def test_reaches_a_goal_in_the_loop(nav: Loop) -> None:
    nav.goal(1.5, 25.0, goal_id=7)
    status = nav.run(600, lambda s: s.state is NavState.REACHED)
    assert status.state is NavState.REACHED
    assert status.goal_id == 7
    assert math.degrees(status.theta) == pytest.approx(25.0, abs=1.0)
    assert status.d == pytest.approx(1.5, abs=0.03)


def test_lidar_guard_blocks_then_turns_to_the_centre_and_waits(nav: Loop) -> None:
    nav.goal(1.5, 40.0, goal_id=3)
    assert nav.run(20).state is NavState.MOVING
    nav.scan_points = [(0.05, 0.3), (-0.1, 0.32), (0.2, 0.3), (0.0, 0.4)]  # a Turtlebot ahead
    status = nav.run(1)
    assert status.state is NavState.BLOCKED
    assert status.goal_id == 3
    assert status.reason.startswith("lidar: 4 returns")
    nav.scan_points = []  # it went away: the goal was dropped, the planner decides
    cmd, status = nav.step()
    assert status.state is NavState.BLOCKED
    assert cmd.v == 0.0
    nav.goal(1.5, 40.0, goal_id=4)
    assert nav.run(1).state is NavState.MOVING


def test_map_guard_blocks_on_a_wall_in_the_way(
    nav: Loop, robot_config: Callable[..., RobotConfig]
) -> None:
    from robotd.nav.obstacles import pretreat

    data = np.zeros((200, 200), np.int8)
    # A wall across the path: the robot starts at map (2.5, 0.5) heading +y.
    data[int((0.5 + 0.5 + 5.0) / 0.05) : int((0.5 + 0.5 + 5.0) / 0.05) + 2, :] = 100
    grid = OccupancyGrid(0.0, 0.05, Pose2D(-5.0, -5.0, 0.0), data, 1)
    nav.plugin.inflated = pretreat(grid, nav.plugin.guards)
    nav.goal(1.5, 80.0)
    status = nav.run(200, lambda s: s.state is not NavState.MOVING)
    assert status.state is NavState.BLOCKED
    assert status.reason == "map: obstacle ahead"
    y = nav.world.pose.y
    assert y < 1.0 - nav.plugin.guards.robot_radius  # stopped short of the wall


def test_no_scan_means_no_motion(nav: Loop) -> None:
    nav.goal(1.5, 30.0)
    nav.publish_scans = False
    cmd, status = nav.step()
    assert (cmd.v, cmd.omega) == (0.0, 0.0)
    assert status.state is NavState.WAITING
    assert status.reason == "blind: no scan yet"


@pytest.mark.parametrize("blocked_first", [False, True])
def test_blind_means_still_and_waiting_whatever_it_was_doing(
    nav: Loop, blocked_first: bool
) -> None:
    """Issue 13: with the lidar unplugged the robot spun 441° at 1.5 rad/s (the pose timeout
    was armed only while v ≠ 0, and a blocked robot turns towards the centre on a pose that
    no longer changes) and the planner took "no recent scan" for an obstacle. Blind is a
    wait: no velocity at all, turning included, the goal kept, nothing for the planner to
    detour on; with scans back the robot goes on."""
    nav.goal(1.5, 60.0, goal_id=5)
    assert nav.run(20).state is NavState.MOVING
    if blocked_first:  # a robot ahead: blocked, it turns towards the centre
        nav.scan_points = [(0.05, 0.3), (-0.1, 0.32), (0.2, 0.3), (0.0, 0.4)]
        assert nav.run(1).state is NavState.BLOCKED
        nav.world.pose = nav.world.pose @ Pose2D(0.0, 0.0, 0.5)  # far from tangential
    nav.publish_scans = False  # unplugged; SLAM's pose stops with it
    nav.publish_frames = False
    steps = [nav.step() for _ in range(50)]
    timeout_ticks = round(nav.plugin.guards.scan_timeout_s * nav.plugin.cfg.rate_hz) + 1
    blind = steps[timeout_ticks:]
    assert all((cmd.v, cmd.omega) == (0.0, 0.0) for cmd, _ in blind)  # turning included
    if blocked_first:  # the block stands (the planner had its say), but nothing moves
        assert {s.state for _, s in blind} == {NavState.BLOCKED}
    else:
        assert {s.state for _, s in blind} == {NavState.WAITING}
        assert all(s.reason.startswith("blind: no scan for") for _, s in blind)
    assert {s.goal_id for _, s in steps} == {5}
    nav.scan_points = []
    nav.publish_scans = nav.publish_frames = True
    if blocked_first:
        nav.goal(1.5, 60.0, goal_id=6)  # the planner's answer to the block
    status = nav.run(600, lambda s: s.state is not NavState.MOVING)
    assert status.state is NavState.REACHED


@pytest.mark.parametrize("stale", ["pose", "odometry"])
def test_a_stale_pose_or_odometry_stops_every_motion(nav: Loop, stale: str) -> None:
    nav.goal(1.5, 60.0)
    nav.run(5)
    if stale == "pose":
        nav.publish_frames = False
    else:
        nav.publish_odom = False
    cfg = nav.plugin.cfg
    timeout = cfg.pose_timeout_s if stale == "pose" else cfg.odom_timeout_s
    status = nav.run(int(timeout * cfg.rate_hz) + 2)
    assert status.state is NavState.WAITING
    assert status.reason.startswith(stale)
    cmd, _ = nav.step()
    assert (cmd.v, cmd.omega) == (0.0, 0.0)
    nav.publish_frames = nav.publish_odom = True
    nav.run(1)
    cmd, status = nav.step()
    assert status.state is NavState.MOVING
    assert cmd.v != 0.0


def nevers_at(phi: float, received: float) -> PeerState:
    """Nevers' report: on our circle at bearing ``phi`` (its centre frame is ours)."""
    pose = Pose2D(1.5 * math.cos(phi), 1.5 * math.sin(phi), phi + math.pi / 2)
    return PeerState("nevers", received, 0, (0.0, 0.0), pose, None, None)


@pytest.mark.parametrize("case", ["merged", "unmerged", "parked"])
def test_a_known_robot_ahead_is_waited_for_an_unknown_or_parked_one_is_an_obstacle(
    nav: Loop, case: str
) -> None:
    """`robotd sim --robots 6`: the lidar guard saw the robot ahead, the planner detoured
    outwards into the others. A merged peer ahead is traffic: wait, keep the goal."""
    nav.goal(1.5, 90.0, goal_id=9)
    nav.run(3)
    phi = 0.55 / 1.5  # 0.55 m of arc ahead: within the spacing, its shafts in the guard
    if case == "parked":
        for k in range(30):
            nav.plugin.on_peer(nevers_at(phi, nav.now - 30.0 + k))
    else:
        nav.plugin.on_peer(nevers_at(phi, nav.now))
    if case != "unmerged":
        nav.plugin.merged = {"nevers": 0.0}
    nav.scan_points = [(0.25 + 0.05 * k, 0.4) for k in range(-1, 2)]  # its shafts, ahead
    cmd, status = nav.step()
    if case == "merged":
        assert status.state is NavState.WAITING
        assert status.reason == "robot: waiting for nevers"
        assert (cmd.v, cmd.omega) == (0.0, 0.0)
        assert status.goal_id == 9
    else:
        assert status.state is NavState.BLOCKED
        assert status.reason.startswith("lidar")


@pytest.mark.parametrize(
    "goal",
    [
        NavGoal(0.0, float("nan"), 0.0),
        NavGoal(0.0, 0.05, 0.0),
        NavGoal(0.0, 1e6, 0.0),
        NavGoal(0.0, 1.5, 0.0, speed=-1.0),
        NavGoal(0.0, 1.5, 0.0, direction=5),
    ],
)
def test_invalid_goals_are_refused_not_driven(nav: Loop, goal: NavGoal) -> None:
    nav.plugin._on_goal(nav.ctx, goal)
    status = nav.run(1)
    assert status.state is NavState.BLOCKED
    assert status.reason.startswith("invalid goal")


def test_safety_event_blocks_and_stop_stops(nav: Loop) -> None:
    nav.goal(1.5, 60.0)
    nav.run(3)
    nav.plugin._on_safety(nav.ctx, SafetyEvent(nav.now, "bumper", "pressed"))
    status = nav.run(1)
    assert status.state is NavState.BLOCKED
    assert status.reason.startswith("safety: bumper")
    nav.goal(1.5, 60.0)
    assert nav.run(1).state is NavState.MOVING
    nav.plugin._on_stop(nav.ctx, NavStop(nav.now))
    cmd, status = nav.step()
    assert (cmd.v, cmd.omega, status.state) == (0.0, 0.0, NavState.STOPPED)


def test_without_centre_it_waits(nav: Loop) -> None:
    nav.goal(1.5, 60.0)
    nav.publish_frames = False
    cmd, status = nav.step()
    assert cmd.v == 0.0
    assert status.state is NavState.WAITING
    assert status.reason == "no centre/pose yet"


# -- on the bus ---------------------------------------------------------------------------


def publish_senses(ctx: PluginContext, world: Unicycle) -> None:
    """What the drivers, SLAM and the centre broadcaster would publish of the world now."""
    now = time.monotonic()
    pose = world.observed_pose()
    ctx.bus.publish(ODOM, Odometry(now, world.pose, 0.0, 0.0))
    ctx.bus.publish(POSE, PoseStamped(now, pose))
    ctx.bus.publish(FRAMES, frames_for(pose, now))
    ctx.bus.publish(SCAN, clear_scan(now - 0.1))


@contextlib.asynccontextmanager
async def world_on_bus(ctx: PluginContext, world: Unicycle) -> AsyncIterator[None]:
    """The robot's body, its sensors and the centre broadcaster: CMD_VEL in; ODOM, POSE,
    FRAMES and SCAN out."""
    loop = asyncio.get_running_loop()
    commands = ctx.bus.subscribe(CMD_VEL, "latest")

    async def body() -> None:
        while True:
            cmd = await commands.get()
            world.advance(loop.time())
            world.drive(cmd.v, cmd.omega)
            publish_senses(ctx, world)

    world.t = loop.time()
    publish_senses(ctx, world)
    task = asyncio.create_task(body(), name="test.world")
    try:
        yield
    finally:
        await cancel_and_wait(task)
        commands.close()


async def test_plugin_on_the_bus_reaches_a_goal_and_pretreats_maps_off_loop(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"controller": {"speed": 0.4, "rate_hz": 20.0}})
    ctx = make_ctx(robot, "nav")
    statuses = ctx.bus.subscribe(NAV_STATUS, "queue", maxsize=10_000)
    plugin = NavPlugin(robot)
    world = Unicycle(START, UnicycleNoise(), seed=2)
    async with world_on_bus(ctx, world):
        task = asyncio.create_task(plugin.run(ctx), name="test.nav")
        try:
            await statuses.get()  # it runs and has subscribed
            ctx.bus.publish(NAV_GOAL, NavGoal(0.0, 1.5, math.radians(15), goal_id=11))
            async with asyncio.timeout(30):
                while (s := await statuses.get()).state is not NavState.REACHED:
                    assert s.state is not NavState.BLOCKED, s.reason
            assert s.goal_id == 11
            # A map with a wall right ahead of the robot's tangent: the next goal is blocked.
            ahead = world.pose.apply((0.35, 0.0))
            data = np.zeros((200, 200), np.int8)
            r, c = int((ahead[1] + 5.0) / 0.05), int((ahead[0] + 5.0) / 0.05)
            data[r - 3 : r + 3, c - 3 : c + 3] = 100
            ctx.bus.publish(MAP_TOPIC, OccupancyGrid(0.0, 0.05, Pose2D(-5.0, -5.0, 0.0), data, 5))
            ctx.bus.publish(NAV_GOAL, NavGoal(0.0, 1.5, math.radians(60), goal_id=12))
            async with asyncio.timeout(30):
                while (s := await statuses.get()).state is not NavState.BLOCKED:
                    pass
            assert s.reason == "map: obstacle ahead"
            assert plugin.inflated is not None
            assert plugin.inflated.version == 5
            ctx.bus.publish(NAV_STOP, NavStop(0.0))
            async with asyncio.timeout(30):
                while (s := await statuses.get()).state is not NavState.STOPPED:
                    pass
        finally:
            await cancel_and_wait(task)


async def test_the_controller_and_the_mux_keep_the_daemon_healthy_while_they_tick(
    robot_config: Callable[..., RobotConfig],
) -> None:
    """A stuck controller or mux must make the daemon unhealthy (systemd's watchdog then
    kills it): both beat every period, and a silence longer than their limit is named."""
    robot = robot_config(critical=[], pipeline=["safety", "nav"])
    daemon = Daemon(robot, {"safety": SafetyPlugin, "nav": NavPlugin})
    statuses = daemon.bus.subscribe(NAV_STATUS, "queue")
    commands = daemon.bus.subscribe(BASE_CMD, "queue")
    task = asyncio.create_task(daemon.run(), name="test.daemon")
    try:
        async with asyncio.timeout(30):  # each has ticked once (it beats before it sends)
            await statuses.get()
            await commands.get()
        assert all(s.ctx.last_beat is not None for s in daemon.supervised)
        assert daemon.health() == Health(True, "running")
        limits = [NavPlugin.heartbeat_s, SafetyPlugin.heartbeat_s]
        assert None not in limits
        later = time.monotonic() + max(limit or 0.0 for limit in limits) + 1.0
        health = daemon.health(later)
        assert not health.motion_safe
        assert "loop silent" in health.status
    finally:
        daemon.request_stop("test over")
        await asyncio.wait_for(task, 30.0)
