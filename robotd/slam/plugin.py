"""The SLAM plugin: scans and odometry in, ``pose`` (map -> base_link) and ``map`` out.

The filter runs in the daemon's thread pool, one update at a time. While it is busy, only
the newest scan is kept (older ones are dropped, as slam_gmapping drops scans it cannot
keep up with). The pose is published for every scan: the best particle's pose at the last
update composed with the odometry travelled since, so consumers get it at scan rate. The
best particle's map is rebuilt and published every ``map_update_interval`` when it changed.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
from dataclasses import dataclass

import numpy as np

from robotd.bus import Subscription
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import (
    MAP,
    ODOM,
    POSE,
    SCAN,
    SLAM_STATUS,
    OccupancyGrid,
    Odometry,
    PoseStamped,
    Scan,
    SlamStatus,
)
from robotd.plugins import Plugin, PluginContext
from robotd.slam.rbpf import Rbpf, StepInfo

ODOM_HISTORY = 512


@dataclass(frozen=True, slots=True)
class Anchor:
    """The best pose in the map and the odometry pose at the same (last updated) scan."""

    map_pose: Pose2D
    odom_pose: Pose2D

    def extrapolate(self, odom: Pose2D) -> Pose2D:
        return self.map_pose @ (self.odom_pose.inverse() @ odom)


class OdometryBuffer:
    """Recent odometry, to read the pose at a scan's stamp (linear interpolation)."""

    def __init__(self, maxlen: int = ODOM_HISTORY) -> None:
        self._stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self._poses: collections.deque[Pose2D] = collections.deque(maxlen=maxlen)

    def add(self, msg: Odometry) -> None:
        if self._stamps and msg.stamp < self._stamps[-1]:
            self._stamps.clear()
            self._poses.clear()
        self._stamps.append(msg.stamp)
        self._poses.append(msg.pose)

    def at(self, stamp: float) -> Pose2D | None:
        """Odometry pose at ``stamp``; clamped to the oldest/newest known, None if empty."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)
        if i == 0:
            return self._poses[0]
        if i >= len(stamps):
            return self._poses[-1]
        t0, t1 = stamps[i - 1], stamps[i]
        a, b = self._poses[i - 1], self._poses[i]
        f = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
        step = a.inverse() @ b
        return a @ Pose2D(f * step.x, f * step.y, f * step.theta)


class SlamPlugin(Plugin):
    name = "slam"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        # Scans arrive as ranges and bearings from base_link's origin (the lidar driver
        # re-expresses an off-centre mount), so the filter's laser sits at the origin.
        self.slam = Rbpf(robot.slam)
        self.odometry = OdometryBuffer()
        self.anchor: Anchor | None = None
        self.map_version = 0
        self.updates = 0
        self.dropped_scans = 0
        self._pending: tuple[Scan, Pose2D] | None = None
        self._wake = asyncio.Event()
        self._changed = False
        self._map_stamp = 0.0
        self._filter_lock = asyncio.Lock()

    async def run(self, ctx: PluginContext) -> None:
        ctx.set_health(True)
        with (
            ctx.bus.subscribe(SCAN, mode="queue", maxsize=8, name="slam") as scans,
            ctx.bus.subscribe(ODOM, mode="queue", maxsize=256, name="slam") as odoms,
        ):
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._collect_odometry(odoms), name="slam-odom")
                tg.create_task(self._filter_loop(ctx), name="slam-filter")
                tg.create_task(self._map_loop(ctx), name="slam-map")
                tg.create_task(self._scan_loop(ctx, scans), name="slam-scans")

    async def _collect_odometry(self, odoms: Subscription[Odometry]) -> None:
        async for msg in odoms:
            self.odometry.add(msg)

    async def _scan_loop(self, ctx: PluginContext, scans: Subscription[Scan]) -> None:
        async for scan in scans:
            odom = self.odometry.at(scan.stamp)
            if odom is None:
                # No odometry yet: nothing to do with the scan, but it gets its answer.
                pose = self.anchor.map_pose if self.anchor is not None else Pose2D()
                status = SlamStatus(scan.stamp, pose, False, self.updates, self.dropped_scans)
                ctx.bus.publish(SLAM_STATUS, status)
                continue
            if self.anchor is not None:
                pose = self.anchor.extrapolate(odom)
                ctx.bus.publish(POSE, PoseStamped(scan.stamp, pose))
            if self._pending is not None:
                self.dropped_scans += 1
            self._pending = (scan, odom)
            self._wake.set()

    async def _filter_loop(self, ctx: PluginContext) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            item, self._pending = self._pending, None
            if item is None:
                continue
            scan, odom = item
            async with self._filter_lock:
                info, anchor = await ctx.in_thread(self._update, scan, odom)
            if info.processed:
                self.updates += 1
                self._changed = True
                self._map_stamp = scan.stamp
                first = self.anchor is None
                self.anchor = anchor
                if first:
                    ctx.bus.publish(POSE, PoseStamped(scan.stamp, anchor.map_pose))
            pose = anchor.map_pose if info.processed else anchor.extrapolate(odom)
            ctx.bus.publish(
                SLAM_STATUS,
                SlamStatus(
                    scan.stamp, pose, info.processed, self.updates, self.dropped_scans, info.neff
                ),
            )

    def _update(self, scan: Scan, odom: Pose2D) -> tuple[StepInfo, Anchor]:
        """One filter step (worker thread)."""
        ranges = np.where(scan.valid, scan.ranges, 0.0)
        info = self.slam.process(scan.stamp, odom.as_array(), scan.angles, ranges)
        best = self.slam.best_pose()
        ref = self.slam.update_odom
        assert ref is not None
        anchor = Anchor(Pose2D(*best.tolist()), Pose2D(*ref.tolist()))
        return info, anchor

    async def _map_loop(self, ctx: PluginContext) -> None:
        period = self.robot.slam.map_update_interval
        while True:
            await asyncio.sleep(period)
            if not self._changed:
                continue
            self._changed = False
            async with self._filter_lock:
                grid = await ctx.in_thread(self.slam.grid_map)
            self.map_version += 1
            ctx.bus.publish(
                MAP,
                OccupancyGrid(
                    stamp=self._map_stamp,
                    resolution=grid.resolution,
                    origin=Pose2D(*grid.origin),
                    data=grid.data,
                    version=self.map_version,
                ),
            )
