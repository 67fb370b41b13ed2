"""The merge plugin on a real bus and process pool: coalescing and keeping the last good merge."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import numpy as np
import pytest
import structlog

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.merge.evidence import ROBOT_BODY_M
from robotd.merge.grid import GridMap
from robotd.merge.plugin import MergePlugin
from robotd.merge.synthetic import robot_map, room
from robotd.messages import (
    CENTER,
    MAP,
    MERGE,
    MERGE_REJECTED,
    PEER_STATE,
    POSE,
    OccupancyGrid,
    PeerState,
    PoseStamped,
    SceneCenter,
)
from robotd.plugins import PluginContext
from tests.merge.support import grid_of, next_merge, peer


def test_report_profile_takes_the_first_accept(robot_config: Callable[..., RobotConfig]) -> None:
    t = MergePlugin(robot_config(merge={"profile": "report"})).tracker
    assert t.update(True, {"b": 1.0}) == {"b": 1.0}
    assert t.update(True, {"b": 1.0 + math.pi}) == {"b": 1.0 + math.pi}  # no flip guard
    assert MergePlugin(robot_config()).tracker.update(True, {"b": 1.0}) is None


@pytest.fixture(scope="module")
def room_maps() -> dict[str, GridMap]:
    """Maps of the report's room (built outside the event loop: ray casting takes a while):
    lyon and nevers with objects, nevers without them (180° ambiguous)."""
    w = room(True)
    return {
        "lyon": robot_map(w, 0.0, 30.0, 2.0, 10.0, "lyon"),
        "nevers": robot_map(w, 120.0, 30.0, 2.0, -75.0, "nevers"),
        "nevers_symmetric": robot_map(room(False), 120.0, 30.0, 2.0, -75.0, "nevers"),
    }


async def test_worker_coalesces_and_keeps_last_good_merge(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    room_maps: dict[str, GridMap],
) -> None:
    robot = robot_config()
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    good = [room_maps["lyon"], room_maps["nevers"]]
    sym = room_maps["nevers_symmetric"]
    results = ctx.bus.subscribe(MERGE, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    logs = structlog.testing.capture_logs()
    try:
        lines = logs.__enter__()
        ctx.bus.publish(CENTER, SceneCenter(0.0, *good[0].center))
        ctx.bus.publish(MAP, grid_of(good[0], 1))
        for seq in range(1, 6):  # a burst: only the newest may be computed after the first
            ctx.bus.publish(PEER_STATE, peer("nevers", good[1], seq))
            await asyncio.sleep(0)
        res = await next_merge(results, plugin, plugin._revision)
        assert len(plugin.cycles) < 5
        assert res.accepted, res.scores
        assert plugin.history[0][1].current is None  # the first merge waits for confirmation
        ctx.bus.publish(PEER_STATE, peer("nevers", good[1], 6))
        res = await next_merge(results, plugin, plugin._revision)
        assert res.accepted, res.scores
        assert res.current is not None
        assert res.depart_owner == "lyon"
        first = res.current["nevers"]
        assert abs(math.degrees(first) - (-85.0)) <= 0.2
        # a symmetric peer map is rejected; the good merge stays in use
        ctx.bus.publish(PEER_STATE, peer("nevers", sym, 10))
        res = await next_merge(results, plugin, plugin._revision)
        assert not res.accepted
        assert res.current == {"nevers": first}
        assert res.depart_owner == "lyon"
        # every cycle at debug; at info the first cycle's summary (then one a minute) and
        # the one change of the merge in use
        info = [x["event"] for x in lines if x["log_level"] != "debug"]
        assert info[0] == "merge cycles", info
        assert [e for e in info if e != "merge cycles"] == ["merge in use"], info
        assert sum(x["event"] == "merge cycle" for x in lines) == len(plugin.cycles)
    finally:
        logs.__exit__(None, None, None)
        await cancel_and_wait(task)
        results.close()


async def test_worker_skips_an_unusable_peer_map(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    room_maps: dict[str, GridMap],
) -> None:
    robot = robot_config()
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    good = room_maps["lyon"]
    bad = OccupancyGrid(0.0, 0.0, Pose2D(), np.zeros((5, 5), np.int8), 1)
    results = ctx.bus.subscribe(MERGE, mode="queue")
    refused = ctx.bus.subscribe(MERGE_REJECTED, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    await asyncio.sleep(0)  # let the plugin subscribe: the bad map must reach it
    try:
        ctx.bus.publish(CENTER, SceneCenter(0.0, *good.center))
        ctx.bus.publish(MAP, grid_of(good, 1))
        ctx.bus.publish(PEER_STATE, PeerState("nevers", 0.0, 1, (0.0, 0.0), None, None, bad))
        async with asyncio.timeout(30):  # refused at the intake, counted: no cycle for it
            counts = await refused.get()
        assert counts.counts == {"nevers": {"resolution": 1}}
        assert results.get_nowait() is None
        ctx.bus.publish(PEER_STATE, peer("nevers", room_maps["nevers"], 2))
        res = await next_merge(results, plugin, plugin._revision)
        assert res.accepted
        assert not task.done()
    finally:
        await cancel_and_wait(task)
        results.close()


async def test_worker_bands_the_robots_from_our_pose_and_the_peers(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    # the robots are in the maps where they drove: their distances from the centre
    robot = robot_config()
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")

    async def turns() -> None:
        for _ in range(10):
            await asyncio.sleep(0)

    try:
        await turns()
        ctx.bus.publish(CENTER, SceneCenter(0.0, 1.0, 2.0))
        await turns()
        assert plugin.band is None
        ctx.bus.publish(POSE, PoseStamped(0.0, Pose2D(2.5, 2.0, 0.3)))  # 1.5 m from it
        await turns()
        assert plugin.band == pytest.approx((1.5 - ROBOT_BODY_M, 1.5 + ROBOT_BODY_M))
        peer_pose = Pose2D(0.0, -1.9, 0.0)  # in the peer's centre frame
        ctx.bus.publish(PEER_STATE, PeerState("nevers", 0.0, 1, (0.0, 0.0), peer_pose, None, None))
        await turns()
        assert plugin.band == pytest.approx((1.5 - ROBOT_BODY_M, 1.9 + ROBOT_BODY_M))
    finally:
        await cancel_and_wait(task)


async def test_a_merge_of_static_maps_is_confirmed(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    room_maps: dict[str, GridMap],
) -> None:
    """Robots that stopped publish no new map: the first accept is computed again on the
    same maps once they stayed the same ``confirm_hold_s``, and confirmed."""
    robot = robot_config(merge={"confirm_hold_s": 0.1})
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    lyon, nevers = room_maps["lyon"], room_maps["nevers"]
    results = ctx.bus.subscribe(MERGE, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    try:
        ctx.bus.publish(CENTER, SceneCenter(0.0, *lyon.center))
        ctx.bus.publish(MAP, grid_of(lyon, 1))
        ctx.bus.publish(PEER_STATE, peer("nevers", nevers, 1))
        first = await next_merge(results, plugin, plugin._revision)
        assert first.accepted
        assert first.current is None  # waits for its confirmation
        revision = plugin._revision
        again = await next_merge(results, plugin, revision)  # no new input
        assert plugin._revision == revision
        assert list(plugin.cycles) == [revision, revision]
        assert again.accepted
        assert again.current == again.rotations
        assert not plugin.tracker.extending  # nothing waits: the next cycle waits for input
    finally:
        await cancel_and_wait(task)
        results.close()
