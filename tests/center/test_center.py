"""The centre broadcaster: the frame tree of Fig. 3.10, the depart point, peers after a merge."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import pytest

from robotd.center.core import CenterState
from robotd.center.plugin import CenterPlugin
from robotd.config import RobotConfig
from robotd.frames import Pose2D, circle_coordinates
from robotd.messages import (
    CENTER,
    FRAMES,
    MERGE,
    PEER_STATE,
    POSE,
    MergeResult,
    PeerState,
    PoseStamped,
    SceneCenter,
)
from robotd.plugins import PluginContext


def peer(name: str, pose: Pose2D, depart: Pose2D) -> PeerState:
    return PeerState(name, 0.0, 1, (0.0, 0.0), pose, depart, None)


def merge(rotations: dict[str, float], owner: str | None = None) -> MergeResult:
    return MergeResult(0.0, True, rotations, {}, "similarity", "", 1.0, rotations, owner)


def test_depart_is_where_the_robot_was_when_the_centre_came() -> None:
    state = CenterState("lyon")
    state.on_pose(PoseStamped(0.0, Pose2D(0.0, 0.0, 0.3)))
    state.on_center(SceneCenter(0.0, 1.5, 0.0))
    tree = state.tree()
    depart = tree.lookup("center", "depart")
    assert depart.is_close(Pose2D(-1.5, 0.0, 0.0), 1e-9)  # x axis towards the centre
    # The robot moves on: the depart point stays put, θ grows counter-clockwise.
    state.on_pose(PoseStamped(1.0, Pose2D(1.5 - 1.5 * math.cos(0.2), -1.5 * math.sin(0.2), 0.0)))
    tree = state.tree()
    d, theta = circle_coordinates(
        tree.lookup("center", "base_link"), tree.lookup("center", "depart")
    )
    assert math.isclose(d, 1.5)
    assert math.isclose(theta, 0.2)


def test_no_centre_no_center_frame() -> None:
    state = CenterState("lyon")
    state.on_pose(PoseStamped(0.0, Pose2D(1.0, 2.0, 0.0)))
    tree = state.tree()
    assert "base_link" in tree
    assert "center" not in tree


def test_peers_hang_under_their_rotated_centre() -> None:
    state = CenterState("nevers")
    state.on_pose(PoseStamped(0.0, Pose2D()))
    state.on_center(SceneCenter(0.0, 0.0, 1.5))
    state.on_peer(peer("lyon", Pose2D(1.5, 0.0, math.pi / 2), Pose2D(1.5, 0.0, math.pi)))
    before = state.tree().lookup("center", "base_link/lyon")
    assert before.is_close(Pose2D(1.5, 0.0, math.pi / 2))  # rotation unknown: zero
    state.on_merge(merge({"lyon": math.pi / 2}))
    after = state.tree().lookup("center", "base_link/lyon")
    assert after.is_close(Pose2D(0.0, 1.5, math.pi), 1e-9)


def test_common_depart_after_merge() -> None:
    state = CenterState("nevers")
    state.on_pose(PoseStamped(0.0, Pose2D()))
    state.on_center(SceneCenter(0.0, 0.0, 1.5))
    lyon_depart = Pose2D(1.5, 0.0, math.pi)
    state.on_peer(peer("lyon", Pose2D(1.5, 0.0, 0.0), lyon_depart))
    state.on_merge(merge({"lyon": math.pi / 2}, owner="lyon"))
    depart = state.tree().lookup("center", "depart")
    # Lyon's depart, seen in our centre frame.
    assert depart.is_close(Pose2D(0.0, 0.0, math.pi / 2) @ lyon_depart, 1e-9)
    # The owner itself keeps its own depart.
    owner = CenterState("lyon")
    owner.on_pose(PoseStamped(0.0, Pose2D()))
    owner.on_center(SceneCenter(0.0, 1.5, 0.0))
    own = owner.tree().lookup("center", "depart")
    owner.on_merge(merge({"nevers": 0.5}, owner="lyon"))
    assert owner.tree().lookup("center", "depart").is_close(own)


def test_rejections_without_current_merge_change_nothing() -> None:
    state = CenterState("lyon")
    assert not state.on_merge(MergeResult(0.0, False, {}, {}, "similarity", "", 1.0, None))


async def test_plugin_publishes_frames(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"center": [1.0, 0.0]})
    ctx = make_ctx(robot, "center")
    frames = ctx.bus.subscribe(FRAMES, "latest")
    task = asyncio.create_task(CenterPlugin(robot).run(ctx))
    try:
        ctx.bus.publish(POSE, PoseStamped(0.0, Pose2D()))
        async with asyncio.timeout(2):
            while True:
                tree = (await frames.get()).tree
                if "depart" in tree:
                    break
        assert ctx.bus.latest(CENTER) == SceneCenter(ctx.bus.latest(CENTER).stamp, 1.0, 0.0)  # type: ignore[union-attr]
        assert tree.lookup("center", "depart").is_close(Pose2D(-1.0, 0.0, 0.0))
        ctx.bus.publish(PEER_STATE, peer("nevers", Pose2D(0.0, 1.0, 0.0), Pose2D(0.0, 1.0, 0.0)))
        ctx.bus.publish(MERGE, merge({"nevers": 0.0}))
        async with asyncio.timeout(2):
            while "base_link/nevers" not in (await frames.get()).tree:
                pass
    finally:
        task.cancel()


def test_adopted_depart_is_held_through_small_refinements() -> None:
    state = CenterState("nevers")
    state.on_pose(PoseStamped(0.0, Pose2D()))
    state.on_center(SceneCenter(0.0, 0.0, 1.5))
    lyon_depart = Pose2D(1.5, 0.0, math.pi)
    state.on_peer(peer("lyon", Pose2D(1.5, 0.0, 0.0), lyon_depart))
    state.on_merge(merge({"lyon": 1.0}, owner="lyon"))
    first = state.tree().lookup("center", "depart")
    state.on_merge(merge({"lyon": 1.0 + math.radians(0.5)}, owner="lyon"))
    assert state.tree().lookup("center", "depart").is_close(first)
    # The peer frames follow every refinement, the depart point does not.
    assert state.tree().lookup("center", "center/lyon").theta == pytest.approx(
        1.0 + math.radians(0.5)
    )
    state.on_merge(merge({"lyon": 1.0 + math.radians(5.0)}, owner="lyon"))
    moved = state.tree().lookup("center", "depart")
    assert moved.is_close(Pose2D(0.0, 0.0, 1.0 + math.radians(5.0)) @ lyon_depart, 1e-9)
