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
from robotd.merge.synthetic import robot_map, room
from robotd.merge.worker import MergePlugin, MergeTracker, change_of, turns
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


def test_tracker_keeps_good_merge_and_confirms_every_change() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    assert t.update(False, {"b": 1.0}) is None
    assert t.update(True, {"b": 1.0}) is None  # a first merge waits for its confirmation
    assert t.update(True, {"b": 1.01}) == {"b": 1.01}
    assert t.update(False, {"b": 2.0}) == {"b": 1.01}  # a rejection never unsets
    assert t.update(True, {"b": 1.0}) == {"b": 1.0}  # refinement: at once
    assert t.update(True, {"b": 1.0, "c": 0.5}) == {"b": 1.0}  # a new peer is a change
    assert t.update(True, {"b": 1.0, "c": 0.51}) == {"b": 1.0, "c": 0.51}
    assert t.update(True, {"b": 1.5}) == {"b": 1.0, "c": 0.51}  # contradiction: first win
    assert t.update(False, {}) == {"b": 1.0, "c": 0.51}  # the row is broken
    assert t.update(True, {"b": 1.5}) == {"b": 1.0, "c": 0.51}
    assert t.update(True, {"b": 1.51}) == {"b": 1.51}  # second in a row: replaces


def test_tracker_turns_a_merged_peer_by_180_only_on_strong_evidence() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    t.update(True, {"b": 1.0}, 8)
    t.update(True, {"b": 1.0}, 8)
    flipped = {"b": 1.0 + math.pi}
    for _ in range(3):  # as well supported as the merge in use: never enough
        assert t.update(True, flipped, 8) == {"b": 1.0}
    assert t.update(True, flipped, 12) == {"b": 1.0}
    assert t.update(True, flipped, 13) == flipped


def test_turns_by_a_symmetry_angle_of_the_scene() -> None:
    a = {"b": 0.3, "c": -1.0}
    quarter = {"b": 0.3 + math.pi / 2, "c": -1.0}
    assert turns(a, quarter, 4)
    assert not turns(a, quarter, 2)  # a 90° change is no symmetric turn in a 2-fold scene
    assert turns(a, {"b": 0.3 + math.pi}, 2)
    assert turns(a, {"c": -1.0 + 2 * math.pi / 3 + math.radians(5)}, 6)
    assert not turns(a, {"b": 0.31, "d": 2.0}, 4)  # a refinement and a new peer


def test_tracker_turns_a_merged_peer_by_90_only_on_strong_evidence() -> None:
    t = MergeTracker(confirmations=2, flip_switch=12)
    t.update(True, {"b": 1.0}, 20, 4)
    t.update(True, {"b": 1.0}, 20, 4)
    turned = {"b": 1.0 + math.pi / 2}
    for _ in range(3):
        assert t.update(True, turned, 8, 4) == {"b": 1.0}
    assert t.update(True, turned, 13, 4) == {"b": 1.0}
    assert t.update(True, turned, 13, 4) == turned


def test_report_profile_takes_the_first_accept(robot_config: Callable[..., RobotConfig]) -> None:
    t = MergePlugin(robot_config(merge={"profile": "report"})).tracker
    assert t.update(True, {"b": 1.0}) == {"b": 1.0}
    assert t.update(True, {"b": 1.0 + math.pi}) == {"b": 1.0 + math.pi}  # no flip guard
    assert MergePlugin(robot_config()).tracker.update(True, {"b": 1.0}) is None


def test_only_changes_that_matter_are_news() -> None:
    assert change_of(None, {"b": 1.0}) == "first"
    assert change_of({"b": 1.0}, {"b": 1.0 + math.radians(1.5)}) is None  # a refinement
    assert change_of({"b": 1.0}, {"b": 1.1}) == "rotation"
    assert change_of({"b": 1.0}, {"b": 1.0, "c": 2.0}) == "peers"
    assert change_of({"b": 1.0}, None) is None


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
