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
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameTree, Pose2D, depart_pose
from robotd.messages import (
    CMD_VEL,
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    SCAN,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    OccupancyGrid,
    SafetyEvent,
    Scan,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.nav.plugin import NavPlugin
from robotd.nav.unicycle import Unicycle, UnicycleNoise
from robotd.plugins import PluginContext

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

    def goal(self, d: float, theta_deg: float, **kw: Any) -> None:
        self.plugin._on_goal(self.ctx, NavGoal(self.now, d, math.radians(theta_deg), **kw))

    def run(self, ticks: int, until: Callable[[NavStatus], bool] | None = None) -> NavStatus:
        dt = 1.0 / self.plugin.cfg.rate_hz
        status = None
        for _ in range(ticks):
            if self.publish_frames:
                self.plugin.frames = frames_for(self.world.observed_pose(), self.now)
                self.plugin.frames_rx = self.now
                self.plugin.pose_wait = False
            cmd, status = self.plugin.tick(self.now, dt, clear_scan(self.now, self.scan_points))
            self.world.drive(cmd.v, cmd.omega)
            self.now += dt
            self.world.advance(self.world.t + dt)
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
    cmd, status = nav.plugin.tick(nav.now, 0.1, clear_scan(nav.now))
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
    nav.plugin.frames = frames_for(START, nav.now)
    cmd, status = nav.plugin.tick(nav.now, 0.1, None)
    assert cmd.v == 0.0
    assert status.state is NavState.BLOCKED
    assert status.reason == "lidar: no recent scan"


def test_stale_pose_stops_until_a_fresh_one_arrives(nav: Loop) -> None:
    nav.goal(1.5, 60.0)
    nav.run(5)
    nav.publish_frames = False
    timeout_ticks = int(nav.plugin.cfg.pose_timeout_s * nav.plugin.cfg.rate_hz) + 2
    status = nav.run(timeout_ticks)
    assert status.state is NavState.MOVING
    assert "pose" in status.reason
    cmd, _ = nav.plugin.tick(nav.now, 0.1, clear_scan(nav.now))
    assert cmd.v == 0.0
    nav.publish_frames = True
    nav.run(1)
    cmd, status = nav.plugin.tick(nav.now, 0.1, clear_scan(nav.now))
    assert cmd.v != 0.0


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
    cmd, status = nav.plugin.tick(nav.now, 0.1, clear_scan(nav.now))
    assert (cmd.v, cmd.omega, status.state) == (0.0, 0.0, NavState.STOPPED)


def test_without_centre_it_waits(nav: Loop) -> None:
    nav.goal(1.5, 60.0)
    cmd, status = nav.plugin.tick(nav.now, 0.1, clear_scan(nav.now))
    assert cmd.v == 0.0
    assert status.reason == "no centre/pose yet"


# -- on the bus ---------------------------------------------------------------------------


@contextlib.asynccontextmanager
async def world_on_bus(ctx: PluginContext, world: Unicycle) -> AsyncIterator[None]:
    """The robot's body and the centre broadcaster: CMD_VEL in; FRAMES and SCAN out."""
    loop = asyncio.get_running_loop()
    commands = ctx.bus.subscribe(CMD_VEL, "latest")

    async def body() -> None:
        while True:
            cmd = await commands.get()
            now = loop.time()
            world.advance(now)
            world.drive(cmd.v, cmd.omega)
            ctx.bus.publish(FRAMES, frames_for(world.observed_pose(), now))
            ctx.bus.publish(SCAN, clear_scan(time.monotonic()))

    world.t = loop.time()
    ctx.bus.publish(FRAMES, frames_for(world.pose, world.t))
    ctx.bus.publish(SCAN, clear_scan(time.monotonic()))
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
