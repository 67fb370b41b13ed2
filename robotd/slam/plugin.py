"""The SLAM plugin: scans and odometry in, ``pose`` (map -> base_link) and ``map`` out.

The pure part is :class:`~robotd.slam.frontend.SlamFrontEnd`. The filter runs in the
daemon's thread pool, one update at a time. While it is busy, only the newest scan is kept
(older ones are dropped, as slam_gmapping drops scans it cannot keep up with). The pose is
published for every scan: the best particle's pose at the last update composed with the
odometry travelled since, so consumers get it at scan rate. The best particle's own map is
exported and published every ``map_update_interval`` when it changed.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from robotd.bus import Subscription
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.log import Throttle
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
from robotd.slam.config import SlamConfig
from robotd.slam.frontend import PreparedScan, SavedSlam, SlamFrontEnd
from robotd.slam.rbpf import StepInfo
from robotd.state import StateError, StateStore

SAVED_MAP = "slam-map.npz"
"""The state piece of the map, its pose and odometry (durable, at every map update)."""
SAVED_POSE = "slam-pose"
"""The newest pose in that map (at every filter update; it only has to outlive the process)."""
SAVE_WARNING_S = 300.0
STRAYED_LOG_S = 60.0
"""Updates whose matches strayed from the odometry are told at most once per this."""


def load_saved(store: StateStore) -> tuple[SavedSlam | None, str]:
    """The saved map with the newest saved pose; or None and why not ("" if there is none)."""
    try:
        data = store.load_bytes(SAVED_MAP)
        if data is None:
            return None, ""
        saved = SavedSlam.decode(data)
        pose = store.load_json(SAVED_POSE)
    except (StateError, ValueError) as exc:
        return None, str(exc)
    if pose is not None and pose.get("session") == saved.session:
        try:
            newer = [Pose2D(*(float(v) for v in pose[k])) for k in ("pose", "odom")]
            return saved.moved_to(newer[0], newer[1], int(pose["epoch"])), ""
        except (KeyError, TypeError, ValueError):
            pass  # the map's own pose is a few seconds older, and fine
    return saved, ""


class SlamPlugin(Plugin[SlamConfig]):
    """gmapping: the filter updates in the thread pool, the map published on a period.

    Reads ``scan``, ``odom``. Publishes ``pose``, ``map``, ``slam_status``.
    """

    name = "slam"
    section = "slam"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.slam = SlamFrontEnd(robot)
        self.map_version = 0
        self.updates = 0
        self.dropped_scans = 0
        self.save_failures = 0
        self._pending: PreparedScan | None = None
        self._wake = asyncio.Event()
        self._changed = False
        self._map_stamp = 0.0
        self._filter_lock = asyncio.Lock()
        self._save_warning = Throttle(SAVE_WARNING_S)
        self._strayed_log = Throttle(STRAYED_LOG_S)
        self.strayed_updates = 0
        """Filter updates where some particle's match was refused (``slam.match_gate``)."""
        self._last_save_error = ""
        self._failures_reported = 0

    async def run(self, ctx: PluginContext) -> None:
        with (
            ctx.bus.subscribe(SCAN, mode="queue", maxsize=8, name="slam") as scans,
            ctx.bus.subscribe(ODOM, mode="queue", maxsize=256, name="slam") as odoms,
        ):
            saved, problem = await ctx.in_thread(load_saved, ctx.store)
            if problem:
                ctx.log.warning("saved SLAM map unusable; starting a new map", problem=problem)
            if saved is not None:
                self.slam = SlamFrontEnd(self.robot, saved)
            ctx.set_health(True)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._collect_odometry(odoms), name="slam-odom")
                tg.create_task(self._filter_loop(ctx), name="slam-filter")
                tg.create_task(self._map_loop(ctx), name="slam-map")
                tg.create_task(self._scan_loop(ctx, scans), name="slam-scans")

    async def _collect_odometry(self, odoms: Subscription[Odometry]) -> None:
        async for msg in odoms:
            self.slam.add_odometry(msg)

    async def _scan_loop(self, ctx: PluginContext, scans: Subscription[Scan]) -> None:
        async for scan in scans:
            prepared = self.slam.prepare(scan)
            if prepared is None:
                # No odometry yet: nothing to do with the scan, but it gets its answer.
                anchor = self.slam.anchor
                pose = anchor.map_pose if anchor is not None else Pose2D()
                status = SlamStatus(scan.stamp, pose, False, self.updates, self.dropped_scans)
                ctx.bus.publish(SLAM_STATUS, status)
                continue
            estimate = self.slam.pose(prepared.odom)
            if estimate is not None:
                ctx.bus.publish(POSE, PoseStamped(scan.stamp, estimate))
            if self._pending is not None:
                self.dropped_scans += 1
            self._pending = prepared
            self._wake.set()

    async def _filter_loop(self, ctx: PluginContext) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            scan, self._pending = self._pending, None
            if scan is None:
                continue
            first = self.slam.anchor is None
            restoring = self.slam.restoration is None and first
            async with self._filter_lock:
                info: StepInfo = await ctx.in_thread(self._step, ctx.store, scan)
            if restoring and self.slam.restoration is not None:
                self._report_restoration(ctx)
                first = self.slam.restoration.outcome == "fresh"
            pose = self.slam.pose(scan.odom)
            assert pose is not None  # the first scan with odometry is always processed
            if info.processed:
                self.updates += 1
                self._changed = True
                if info.strayed:
                    self.strayed_updates += 1
                    if (held := self._strayed_log.allow()) is not None:
                        ctx.log.info(
                            "scan matches strayed from the odometry: poses drawn from it",
                            particles=info.strayed, of=self.slam.filter.n,
                            updates=self.strayed_updates, suppressed=held,
                        )  # fmt: skip
                self._map_stamp = scan.stamp
                if first:
                    ctx.bus.publish(POSE, PoseStamped(scan.stamp, pose))
            ctx.bus.publish(
                SLAM_STATUS,
                SlamStatus(
                    scan.stamp, pose, info.processed, self.updates, self.dropped_scans, info.neff
                ),
            )

    def _step(self, store: StateStore, scan: PreparedScan) -> StepInfo:
        """One filter step and, if it updated, the new pose saved (worker thread)."""
        info = self.slam.step(scan)
        anchor = self.slam.anchor
        if info.processed and anchor is not None:
            piece = {
                "session": self.slam.session,
                "pose": list(anchor.map_pose.as_array()),
                "odom": list(anchor.odom_pose.as_array()),
                "epoch": self.slam.epoch,
            }
            self._save(lambda: store.save_json(SAVED_POSE, piece, durable=False))
        return info

    def _save_map(self, store: StateStore) -> None:
        """The map, its pose and odometry, durable (worker thread)."""
        saved = self.slam.saved()
        if saved is not None:
            data = saved.encode()
            self._save(lambda: store.save_bytes(SAVED_MAP, data))

    def _save(self, write: Callable[[], None]) -> None:
        try:
            write()
        except (OSError, ValueError) as exc:
            self.save_failures += 1
            self._last_save_error = str(exc)

    def _report_restoration(self, ctx: PluginContext) -> None:
        r = self.slam.restoration
        assert r is not None
        if r.outcome == "fresh":
            ctx.log.warning(
                "SLAM starts a new map (a new map frame)", reason=r.reason, matched=r.matched
            )
        else:
            ctx.log.info(
                "SLAM goes on in its saved map",
                how=r.outcome,
                matched=round(r.matched, 2),
                moved_m=round(r.moved, 3),
            )

    async def _map_loop(self, ctx: PluginContext) -> None:
        period = self.config.map_update_interval
        while True:
            await asyncio.sleep(period)
            if not self._changed:
                continue
            self._changed = False
            async with self._filter_lock:
                grid = await ctx.in_thread(self.slam.grid_map)
                await ctx.in_thread(self._save_map, ctx.store)
            if (
                self.save_failures > self._failures_reported
                and self._save_warning.allow() is not None
            ):
                ctx.log.warning(
                    "cannot save SLAM's state for a restart",
                    error=self._last_save_error,
                    failures=self.save_failures,
                )
                self._failures_reported = self.save_failures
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
