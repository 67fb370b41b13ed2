"""A restarted daemon without the operator: the centre, our depart point and the merge in
use come back from the state store, on a real bus, as a new daemon would find them."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import structlog

from robotd.aio import cancel_and_wait
from robotd.bus import Bus
from robotd.center.plugin import CenterPlugin
from robotd.config import RobotConfig
from robotd.frames import CENTER as CENTER_FRAME
from robotd.frames import DEPART, Pose2D
from robotd.merge.plugin import MergePlugin
from robotd.merge.synthetic import robot_map, room
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    MERGE,
    PEER_STATE,
    POSE,
    Frames,
    MergeResult,
    PoseStamped,
    SceneCenter,
)
from robotd.plugins import PluginContext
from tests.merge.support import grid_of, next_merge, peer


async def frames_with_depart(sub: object) -> Frames:
    async with asyncio.timeout(10):
        while True:
            msg: Frames = await sub.get()  # type: ignore[attr-defined]
            if DEPART in msg.tree:
                return msg


async def run_center(ctx: PluginContext, robot: RobotConfig, pose: Pose2D) -> tuple[Pose2D, bool]:
    """Start a centre plugin with the robot at ``pose``; the depart point it publishes and
    whether a centre was published without any click."""
    frames = ctx.bus.subscribe(FRAMES, mode="queue", maxsize=64)
    task = asyncio.create_task(CenterPlugin(robot).run(ctx), name="center-under-test")
    try:
        await asyncio.sleep(0)
        published = ctx.bus.latest(CENTER) is not None
        ctx.bus.publish(POSE, PoseStamped(1.0, pose))
        if not published:
            ctx.bus.publish(CENTER, SceneCenter(1.0, 1.5, 0.5))  # the operator's click
        msg = await frames_with_depart(frames)
        return msg.tree.lookup(CENTER_FRAME, DEPART), published
    finally:
        await cancel_and_wait(task)
        frames.close()


async def test_a_restarted_centre_keeps_the_click_and_the_depart_point(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config()
    depart, restored = await run_center(make_ctx(robot, "center"), robot, Pose2D(0.0, 0.0, 0.2))
    assert not restored
    # The restarted daemon: a new bus, the robot somewhere else on its circle by now.
    again = make_ctx(robot, "center", shared_bus=Bus())
    with structlog.testing.capture_logs() as logs:
        depart2, restored = await run_center(again, robot, Pose2D(3.0, 0.5, 3.0))
    assert restored
    assert again.bus.latest(CENTER) is not None
    assert (again.bus.latest(CENTER).x, again.bus.latest(CENTER).y) == (1.5, 0.5)  # type: ignore[union-attr]
    assert depart2.is_close(depart, 1e-9)
    assert [e["event"] for e in logs if e["event"].startswith("centre")] == ["centre restored"]


async def test_a_changed_config_centre_wins_over_the_saved_one(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"center": [1.0, 1.0]})
    await run_center(make_ctx(robot, "center"), robot, Pose2D())
    moved = robot_config(nav={"center": [2.0, -1.0]})
    again = make_ctx(moved, "center", shared_bus=Bus())
    await run_center(again, moved, Pose2D(0.5, 0.0, 0.0))
    center = again.bus.latest(CENTER)
    assert center is not None
    assert (center.x, center.y) == (2.0, -1.0)


async def test_an_unreadable_saved_centre_is_a_fresh_start(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config()
    ctx = make_ctx(robot, "center")
    ctx.store.save_bytes("center.json", b"{half a file")
    with structlog.testing.capture_logs() as logs:
        _, restored = await run_center(ctx, robot, Pose2D())
    assert not restored
    assert any(e["event"] == "saved centre unusable: starting without it" for e in logs)
    infinite = b'{"format": 1, "value": {"center": [1e999, 0.0], "depart": null}}'
    ctx.store.save_bytes("center.json", infinite)
    _, restored = await run_center(make_ctx(robot, "center", shared_bus=Bus()), robot, Pose2D())
    assert not restored


async def test_a_restarted_merge_worker_uses_its_merge_at_once(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config()
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    # Built off the loop: on a loaded machine this takes longer than the blocked-loop guard.
    own = await asyncio.to_thread(robot_map, room(True), 0.0, 30.0, 2.0, 10.0, "lyon")
    other = await asyncio.to_thread(robot_map, room(True), 120.0, 30.0, 2.0, -75.0, "nevers")
    results = ctx.bus.subscribe(MERGE, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    try:
        ctx.bus.publish(CENTER, SceneCenter(0.0, *own.center))
        ctx.bus.publish(MAP, grid_of(own, 1))
        for seq in (1, 2):  # two accepts in a row: the merge is in use
            ctx.bus.publish(PEER_STATE, peer("nevers", other, seq))
            res = await next_merge(results, plugin, plugin._revision)
    finally:
        await cancel_and_wait(task)
        results.close()
    assert res.current is not None
    in_use = res.current
    # The restarted daemon: before any map arrives, its merge is in use again.
    again = make_ctx(robot, "merge", shared_bus=Bus())
    restarted = MergePlugin(robot)
    first = again.bus.subscribe(MERGE, mode="queue", replay_latest=True)
    task = asyncio.create_task(restarted.run(again), name="merge-restarted")
    try:
        async with asyncio.timeout(10):
            msg: MergeResult = await first.get()
    finally:
        await cancel_and_wait(task)
        first.close()
    assert msg.current == in_use
    assert msg.order == "restored"
    assert not msg.accepted
    assert msg.depart_owner == "lyon"
    assert math.isclose(restarted.tracker.current["nevers"], in_use["nevers"])  # type: ignore[index]
