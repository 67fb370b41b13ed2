"""The SLAM plugin on a bus: the filter runs in a thread, pose at scan rate, map updates."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import MAP, ODOM, POSE, SCAN, Odometry, Scan
from robotd.plugins import PluginContext
from robotd.slam.frontend import OdometryBuffer
from robotd.slam.plugin import SlamPlugin
from tests.slam.support_world import cast, loop_path, scan_angles


def _scan(stamp: float, pose: np.ndarray, angles: np.ndarray) -> Scan:
    ranges = cast(pose, angles)  # a Scan is in base_link (the driver handles the mount)
    valid = ranges > 0.0
    return Scan(stamp, angles, ranges, valid, np.full(angles.shape, 47, np.uint8), 0.15, 12.0, 0.1)


def test_odometry_buffer_interpolates() -> None:
    buf = OdometryBuffer()
    assert buf.at(1.0) is None
    buf.add(Odometry(1.0, Pose2D(0.0, 0.0, 0.0), 0.0, 0.0))
    buf.add(Odometry(2.0, Pose2D(1.0, 0.0, 0.2), 0.0, 0.0))
    mid = buf.at(1.5)
    assert mid is not None
    assert math.isclose(mid.theta, 0.1)
    assert 0.45 < mid.x < 0.55
    assert buf.at(0.0) == Pose2D(0.0, 0.0, 0.0)
    assert buf.at(9.0) == Pose2D(1.0, 0.0, 0.2)


async def test_plugin_publishes_pose_and_map_without_blocking(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(
        slam={
            "particles": 4,
            "map_update_interval": 0.05,
            "linearUpdate": 0.0,
            "angularUpdate": 0.0,
            "maxUrange": 10.0,
        },
    )
    ctx = make_ctx(robot, "slam")
    plugin = SlamPlugin(robot)
    poses = ctx.bus.subscribe(POSE, mode="queue", maxsize=1000)
    maps = ctx.bus.subscribe(MAP, mode="latest")
    task = asyncio.create_task(plugin.run(ctx), name="slam-under-test")
    await asyncio.sleep(0)
    angles = scan_angles(180)
    truth = loop_path(40)[:24]
    published: list[Any] = []
    try:
        for k, p in enumerate(truth):
            stamp = 10.0 + 0.1 * k
            ctx.bus.publish(ODOM, Odometry(stamp, Pose2D(*p.tolist()), 0.2, 0.0))
            ctx.bus.publish(SCAN, _scan(stamp, p, angles))
            # let the scan loop run, without waiting for the filter
            await asyncio.sleep(0.01)
        async with asyncio.timeout(60):
            grid = await maps.get()
        while (msg := poses.get_nowait()) is not None:
            published.append(msg)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    assert grid.version >= 1
    assert grid.data.dtype == np.int8
    assert (grid.data == 100).sum() > 50
    assert 1 <= plugin.updates <= len(truth) - plugin.dropped_scans
    assert len(published) >= 1
    assert all(m.frame == "map" and m.child == "base_link" for m in published)
    # the first processed scan defines the map frame at its odometry pose
    first = published[0].pose
    assert abs(first.x - truth[0][0]) < 0.5
    assert abs(first.y - truth[0][1]) < 0.5
