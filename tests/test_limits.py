"""What is physically possible (robotd/limits.py) and the merge's intake that relies on it."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.limits import (
    Box,
    LimitsConfig,
    OutOfBounds,
    check_center,
    check_goal,
    check_map_header,
    grid_box,
    merge_raster_cells,
)
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.merger import Merger
from robotd.merge.params import params_from
from robotd.merge.plugin import MergePlugin
from robotd.merge.synthetic import robot_map, room
from robotd.merge.worker import intake, merge_window
from robotd.messages import (
    CENTER,
    MAP,
    MERGE,
    MERGE_REJECTED,
    PEER_STATE,
    MergeResult,
    OccupancyGrid,
    PeerState,
    SceneCenter,
)
from robotd.plugins import PluginContext

LIMITS = LimitsConfig()


def grid_of(m: GridMap, version: int) -> OccupancyGrid:
    data = np.full(m.codes.shape, -1, np.int8)
    data[m.codes == FREE] = 0
    data[m.codes == OCC] = 100
    return OccupancyGrid(0.0, m.resolution, Pose2D(m.origin[0], m.origin[1], 0.0), data, version)


def test_box_and_grid_box() -> None:
    box = grid_box(0.5, Pose2D(1.0, 2.0, math.pi / 2), 4, 2)  # 2 m × 1 m, turned 90°
    assert (box.xmin, box.ymin, box.xmax, box.ymax) == pytest.approx((0.0, 2.0, 1.0, 4.0))
    assert box.grown(1.0).contains(-1.0, 5.0)
    assert not box.grown(0.5).contains(-1.0, 5.0)
    assert Box(0.0, 0.0, 3.0, 4.0).reach(0.0, 0.0) == pytest.approx(5.0)


def test_a_centre_10_km_away_is_refused() -> None:
    """Issue 14: ``robotd ctl center 9999 0`` was accepted (|x| ≤ 1e4 m on the control
    socket, 1e5 m on the wire) and the merge sized its rasters by that centre."""
    own = Box(-10.0, -10.0, 10.0, 10.0)
    check_center(LIMITS, "centre", 11.5, -11.9, own)
    with pytest.raises(OutOfBounds) as info:
        check_center(LIMITS, "centre", 9999.0, 0.0, own)
    assert info.value.reason == "beyond_coord"
    with pytest.raises(OutOfBounds) as info:
        check_center(LIMITS, "centre", 12.5, 0.0, own)
    assert info.value.reason == "center_outside_map"
    with pytest.raises(OutOfBounds, match="finite"):
        check_center(LIMITS, "centre", math.nan, 0.0, own)


def test_goals_stay_within_reach() -> None:
    kw = {"min_d": 0.18, "max_speed": 0.7}
    check_goal(LIMITS, 1.5, 0.0, 0.1, 1, **kw, reach=4.0)
    for d, theta, speed, direction, reason in [
        (0.1, 0.0, None, 0, "goal_distance"),
        (4.5, 0.0, None, 0, "goal_distance"),  # beyond the map and its margin
        (1.0, math.inf, None, 0, "not_finite"),
        (1.0, 0.0, 0.9, 0, "goal_speed"),
        (1.0, 0.0, None, 2, "goal_direction"),
    ]:
        with pytest.raises(OutOfBounds) as info:
            check_goal(LIMITS, d, theta, speed, direction, **kw, reach=4.0)
        assert info.value.reason == reason
    with pytest.raises(OutOfBounds, match="25"):
        check_goal(LIMITS, 30.0, 0.0, None, 0, **kw)


@pytest.mark.parametrize(
    ("resolution", "origin", "size", "reason"),
    [
        (0.001, Pose2D(), (10, 10), "resolution"),
        (2.0, Pose2D(), (10, 10), "resolution"),
        (0.05, Pose2D(), (2001, 2000), "map_size"),
        (0.05, Pose2D(99.0, 0.0, 0.0), (100, 100), "beyond_coord"),
        (0.05, Pose2D(0.0, 0.0, math.nan), (10, 10), "not_finite"),
    ],
)
def test_maps_beyond_the_limits(
    resolution: float, origin: Pose2D, size: tuple[int, int], reason: str
) -> None:
    with pytest.raises(OutOfBounds) as info:
        check_map_header(LIMITS, "map", resolution, origin, *size)
    assert info.value.reason == reason


@settings(max_examples=200, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    cx=st.floats(-30.0, 30.0),
    cy=st.floats(-30.0, 30.0),
    reach=st.floats(0.5, 10.0),
)
def test_the_window_holds_every_cell_within_reach_and_no_more(
    theta: float, cx: float, cy: float, reach: float
) -> None:
    data = np.arange(200 * 300, dtype=np.int64).reshape(200, 300) % 101
    grid = OccupancyGrid(0.0, 0.1, Pose2D(-12.0, -8.0, theta), data.astype(np.int8))
    try:
        window = merge_window(grid, (cx, cy), reach)
    except OutOfBounds:
        window = None

    def grid_axes(g: OccupancyGrid, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(g.origin.theta), math.sin(g.origin.theta)
        dx, dy = x - g.origin.x, y - g.origin.y
        return (c * dx + s * dy) / g.resolution, (-s * dx + c * dy) / g.resolution

    col, row = grid_axes(grid, cx, cy)
    half = reach / grid.resolution
    inside = [
        (r, c)
        for r in range(int(row - half) - 1, int(row + half) + 2)
        for c in range(int(col - half) - 1, int(col + half) + 2)
        if 0 <= r < 200 and 0 <= c < 300 and abs(r + 0.5 - row) < half and abs(c + 0.5 - col) < half
    ]
    if window is None:
        assert not inside
        return
    assert window.width * window.height <= (2 * half + 2) ** 2
    wcol, wrow = grid_axes(window, cx, cy)
    dc, dr = round(col - wcol), round(row - wrow)
    assert (col - wcol, row - wrow) == pytest.approx((dc, dr), abs=1e-6), "cells stay aligned"
    for r, c in inside:  # every cell within reach is in the window, with its value
        assert window.data[r - dr, c - dc] == grid.data[r, c]


def adversarial_peer() -> tuple[OccupancyGrid, tuple[float, float]]:
    """The worst a peer may send within the limits: the most cells at the finest
    resolution, walls on all four sides, its centre in the middle, so that its window
    reaches the farthest from it."""
    side = math.isqrt(LIMITS.max_map_cells)
    data = np.full((side, side), -1, np.int8)
    data[[0, -1], :] = data[:, [0, -1]] = 100
    data[side // 2, 1:-1] = 0
    half = side * LIMITS.min_resolution_m / 2
    grid = OccupancyGrid(0.0, LIMITS.min_resolution_m, Pose2D(-half, -half, 0.0), data, 1)
    return grid, (0.0, 0.0)


def test_a_merge_allocates_what_the_config_bounds_whatever_a_peer_sends(
    robot_config: Callable[..., RobotConfig],
) -> None:
    """The rasters were sized by a map's extent from its centre: 149 GiB for a centre at
    9999 m. Through the intake every map the merge sees is cut to its window."""
    robot = robot_config()
    own = robot_map(room(True), 0.0, 30.0, 2.0, 10.0, "lyon")
    peer, center = adversarial_peer()
    maps = [
        GridMap.from_occupancy(intake(LIMITS, name, grid, c), c, name)
        for name, grid, c in (("lyon", grid_of(own, 1), own.center), ("nevers", peer, center))
    ]
    merger = Merger(maps, params_from(robot.merge))
    bound = merge_raster_cells(LIMITS, robot.merge.roi_size, robot.merge.translation_search)
    sizes = [p.flat.size for p in merger.prep]
    print(f"\nraster cells per map {sizes}, bound {bound} ({bound / 2**20:.1f} MiB each)")
    assert max(sizes) <= bound
    assert bound < 16 * 2**20


class Recorder:
    """A plugin logger keeping (level, event)."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, level: str) -> Callable[..., None]:
        return lambda event, **_: self.lines.append((level, event))


async def next_result(sub: object) -> MergeResult:
    async with asyncio.timeout(60):
        res: MergeResult = await sub.get()  # type: ignore[attr-defined]
    return res


async def test_a_bad_peer_costs_only_its_own_pairs(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """A peer whose centre lies 10 km off its map is refused at the intake, counted and
    published; the other peer's maps go on merging, and the bad peer is back as soon as
    its input is physically possible again."""
    robot = robot_config()
    ctx = make_ctx(robot, "merge")
    log = Recorder()
    ctx.log = log
    plugin = MergePlugin(robot)
    started = time.monotonic()
    lyon = robot_map(room(True), 0.0, 30.0, 2.0, 10.0, "lyon")
    nevers = robot_map(room(True), 120.0, 30.0, 2.0, -75.0, "nevers")
    results = ctx.bus.subscribe(MERGE, mode="queue")
    refused = ctx.bus.subscribe(MERGE_REJECTED, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    await asyncio.sleep(0)
    try:
        ctx.bus.publish(CENTER, SceneCenter(0.0, *lyon.center))
        ctx.bus.publish(MAP, grid_of(lyon, 1))
        bad = PeerState("auckland", 0.0, 1, (9999.0, 0.0), None, None, grid_of(nevers, 1))
        ctx.bus.publish(PEER_STATE, bad)
        async with asyncio.timeout(30):
            counts = await refused.get()
        assert counts.counts == {"auckland": {"beyond_coord": 1}}
        ctx.bus.publish(PEER_STATE, PeerState("nevers", 0.0, 1, nevers.center, None, None,
                                              grid_of(nevers, 2)))  # fmt: skip
        res = await next_result(results)
        assert res.accepted, res.scores
        assert set(res.rotations) == {"nevers"}
        # the same peer, sane again: merged with the others
        ctx.bus.publish(PEER_STATE, PeerState("auckland", 0.0, 2, nevers.center, None, None,
                                              grid_of(nevers, 3)))  # fmt: skip
        while set((res := await next_result(results)).rotations) != {"nevers", "auckland"}:
            pass
        assert plugin.rejected == {"auckland": {"beyond_coord": 1}}
        assert not task.done()
        # Issue 14: the worker logged every cycle at info. Now: one line per change and a
        # summary of the cycles a minute (the first at once).
        info = [event for level, event in log.lines if level == "info"]
        assert len(plugin.cycles) >= 2
        assert set(info) <= {"merge in use", "merge cycles", "merge.input_accepted"}
        assert info.count("merge cycles") <= 1 + (time.monotonic() - started) / 60.0
        assert info.count("merge in use") <= 2  # nevers taken, then auckland with it
        assert [e for level, e in log.lines if level == "warning"] == ["merge.input_refused"]
    finally:
        await cancel_and_wait(task)
        results.close()
        refused.close()
