"""SLAM across a daemon restart: the saved map and pose, in the same or another odom frame.

The plugin runs on a real bus with a real state directory; a second plugin on the same
directory is the restarted daemon. The synthetic room's map frame is the world frame (the
first odometry pose is the true start), so a continued map frame shows as poses near the
truth.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

import numpy as np
import pytest

from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import MAP, ODOM, SCAN, SLAM_STATUS, OccupancyGrid, Odometry, Scan
from robotd.plugins import PluginContext
from robotd.slam.frontend import SavedSlam
from robotd.slam.plugin import SAVED_MAP, SlamPlugin, load_saved
from robotd.state import StateStore
from tests.slam.support_world import cast, loop_path, noisy_odometry, scan_angles

ANGLES = scan_angles(180)
SLAM = {
    "particles": 6,
    "map_update_interval": 0.05,
    "linearUpdate": 0.0,
    "angularUpdate": 0.0,
    "maxUrange": 10.0,
    "heading_point_sigma": 0.0,  # the made-up odometry turns 4 % too far: no gyro to trust
}


def _scan(stamp: float, pose: np.ndarray) -> Scan:
    ranges = cast(pose, ANGLES)
    return Scan(stamp, ANGLES, ranges, ranges > 0.0, np.full(180, 47, np.uint8), 0.15, 12.0, 0.0)


class Robot:
    """One SLAM plugin on its own bus, fed a scan at a time (each waited for)."""

    def __init__(self, ctx: PluginContext, plugin: SlamPlugin) -> None:
        self.ctx, self.plugin = ctx, plugin
        self.status = ctx.bus.subscribe(SLAM_STATUS, mode="queue", maxsize=100)
        self.maps = ctx.bus.subscribe(MAP, mode="latest")
        self.stamp = 0.0

    async def feed(self, odom: np.ndarray, truth: np.ndarray, epoch: int) -> Pose2D:
        self.stamp += 0.2
        bus = self.ctx.bus
        bus.publish(ODOM, Odometry(self.stamp, Pose2D(*odom.tolist()), 0.2, 0.0, epoch))
        await asyncio.sleep(0)
        bus.publish(SCAN, _scan(self.stamp, truth))
        async with asyncio.timeout(60):
            while True:
                status = await self.status.get()
                if status.stamp == self.stamp:
                    return status.pose

    async def last_map(self) -> OccupancyGrid:
        async with asyncio.timeout(30):
            return await self.maps.get()


@asynccontextmanager
async def running(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> AsyncIterator[Robot]:
    from robotd.bus import Bus

    robot = robot_config(slam=SLAM)
    ctx = make_ctx(robot, "slam", Bus())
    plugin = SlamPlugin(robot)
    task = asyncio.create_task(plugin.run(ctx), name="slam-under-test")
    await asyncio.sleep(0)  # the plugin subscribes before its first await
    try:
        yield Robot(ctx, plugin)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def _path() -> tuple[np.ndarray, np.ndarray]:
    truth = loop_path(64)
    return truth, noisy_odometry(truth, 3)


async def _first_run(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext], steps: int
) -> tuple[OccupancyGrid, Pose2D]:
    """The daemon before it dies: its last map and pose."""
    truth, odom = _path()
    async with running(robot_config, make_ctx) as r:
        for k in range(steps):
            pose = await r.feed(odom[k], truth[k], epoch=1)
        await asyncio.sleep(0.2)  # a map update, and its save
        return await r.last_map(), pose


def _off(pose: Pose2D, where: np.ndarray | Pose2D) -> float:
    p = where if isinstance(where, Pose2D) else Pose2D(*where.tolist())
    return math.hypot(pose.x - p.x, pose.y - p.y)


def _walls(grid: OccupancyGrid) -> int:
    return int((grid.data == 100).sum())


async def test_same_odom_frame_goes_on_in_the_saved_map(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    caplog: pytest.LogCaptureFixture,
) -> None:
    before, last = await _first_run(robot_config, make_ctx, 30)
    truth, odom = _path()
    carried = last @ (Pose2D(*odom[29].tolist()).inverse() @ Pose2D(*odom[34].tolist()))
    async with running(robot_config, make_ctx) as r:
        # the base kept counting while the daemon was down: odometry goes on, same frame
        pose = await r.feed(odom[34], truth[34], epoch=1)
        assert r.plugin.slam.restoration is not None
        assert r.plugin.slam.restoration.outcome == "continued"
        assert _off(pose, carried) < 0.1  # where odometry carried the last pose
        assert _off(pose, truth[34]) < _off(last, truth[29]) + 0.05  # the same map frame
        for k in range(35, 40):
            pose = await r.feed(odom[k], truth[k], epoch=1)
        assert _off(pose, truth[39]) < _off(last, truth[29]) + 0.05
        after = await r.last_map()
    assert _walls(after) >= _walls(before)  # the old walls are there from the start


async def test_another_odom_frame_relocalises_near_the_saved_pose(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    _, last = await _first_run(robot_config, make_ctx, 30)
    truth, _ = _path()
    async with running(robot_config, make_ctx) as r:
        # the base restarted as well: odometry from zero in a new frame, the robot where
        # it stopped, a few centimetres and degrees past its last saved pose
        moved = Pose2D(0.06, -0.03, 0.05)
        pose = await r.feed(np.zeros(3), (Pose2D(*truth[29].tolist()) @ moved).as_array(), 2)
        restoration = r.plugin.slam.restoration
        assert restoration is not None
        assert restoration.outcome == "relocalised"
        expected = last @ moved  # in the saved map's frame
        assert _off(pose, expected) < 0.04
        assert abs(math.remainder(pose.theta - expected.theta, 2 * math.pi)) < math.radians(2)


async def test_robot_carried_away_starts_a_new_map(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    await _first_run(robot_config, make_ctx, 30)
    truth, _ = _path()
    async with running(robot_config, make_ctx) as r:
        elsewhere = truth[29] + np.array([-1.5, 1.0, 2.0])  # far from the saved pose
        pose = await r.feed(np.array([0.3, 0.2, 0.1]), elsewhere, epoch=2)
        restoration = r.plugin.slam.restoration
        assert restoration is not None
        assert restoration.outcome == "fresh"
        # a new map frame: where odometry is now
        np.testing.assert_allclose(pose.as_array(), [0.3, 0.2, 0.1], atol=1e-12)


async def test_unusable_saved_map_starts_afresh(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    tmp_path: Path,
) -> None:
    store = StateStore(tmp_path / "state" / "state")
    store.save_bytes(SAVED_MAP, b"PK\x03\x04 not a map")
    saved, problem = load_saved(store)
    assert saved is None
    assert "unreadable" in problem
    truth, odom = _path()
    async with running(robot_config, make_ctx) as r:
        pose = await r.feed(odom[0], truth[0], epoch=1)
        assert r.plugin.slam.restoration is None
        np.testing.assert_allclose(pose.as_array(), odom[0], atol=1e-12)


async def test_saved_map_round_trips_and_damage_is_named(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    tmp_path: Path,
) -> None:
    await _first_run(robot_config, make_ctx, 12)
    store = StateStore(tmp_path / "state" / "state")
    data = store.load_bytes(SAVED_MAP)
    assert data is not None
    saved = SavedSlam.decode(data)
    again = SavedSlam.decode(saved.encode())
    np.testing.assert_array_equal(again.grid.counts, saved.grid.counts)
    np.testing.assert_array_equal(again.grid.means, saved.grid.means)
    assert (again.pose, again.odom, again.epoch) == (saved.pose, saved.odom, 1)
    with pytest.raises(ValueError, match="unreadable"):
        SavedSlam.decode(data[: len(data) // 2])
    bad = saved.grid.counts.copy()
    bad[0, 0] = (5, 1)  # more hits than visits
    grid = type(saved.grid)(saved.grid.delta, saved.grid.ox, saved.grid.oy, bad, saved.grid.means)
    broken = SavedSlam(saved.session, grid, saved.pose, saved.odom, 1)
    with pytest.raises(ValueError, match="hits exceed visits"):
        SavedSlam.decode(broken.encode())
