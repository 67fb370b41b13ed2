"""Goal sequencing and circumvention: the pure planner, then the plugin on a bus."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameTree, Pose2D, depart_pose
from robotd.messages import (
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    Frames,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
)
from robotd.nav.planner import Planner, PlannerPlugin, Waypoint, plan_from_config
from robotd.plugins import PluginContext


def status(goal: NavGoal, state: NavState, d: float, theta: float, reason: str = "") -> NavStatus:
    return NavStatus(0.0, state, d, theta, goal.goal_id, reason)


def planner() -> Planner:
    return Planner(offset=0.4, pass_arc=0.8, min_d=0.36)


def test_sequence_advances_on_reached_only_for_the_current_goal() -> None:
    p = planner()
    first = p.set_plan([Waypoint(1.5, 0.5, 1), Waypoint(1.5, 1.0, 1)], 0.0)
    assert first is not None
    assert (first.d, first.theta, first.direction) == (1.5, 0.5, 1)
    assert p.on_status(status(first, NavState.MOVING, 1.5, 0.2)) is None
    stale = NavStatus(0.0, NavState.REACHED, 1.5, 0.0, first.goal_id + 99)
    assert p.on_status(stale) is None
    second = p.on_status(status(first, NavState.REACHED, 1.5, 0.5))
    assert second is not None
    assert second.theta == 1.0
    assert second.goal_id != first.goal_id
    assert p.on_status(status(second, NavState.REACHED, 1.5, 1.0)) is None  # plan done
    assert p.current_id == 0


def test_blocked_goal_detours_inwards_passes_and_comes_back() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 2.0, 1)], 0.0)
    assert goal is not None
    a = p.on_status(status(goal, NavState.BLOCKED, 1.5, 0.3, "lidar: 4 returns"))
    assert a is not None
    assert (a.d, a.theta) == pytest.approx((1.1, 0.3))  # radius change inwards, same θ
    b = p.on_status(status(a, NavState.REACHED, 1.1, 0.3))
    assert b is not None
    assert b.d == pytest.approx(1.1)
    assert b.theta == pytest.approx(0.3 + 0.8 / 1.1)  # pass: 0.8 m of arc, goal's way round
    assert b.direction == 1
    c = p.on_status(status(b, NavState.REACHED, 1.1, b.theta))
    assert c is not None
    assert (c.d, c.theta) == pytest.approx((1.5, b.theta))  # come back
    resumed = p.on_status(status(c, NavState.REACHED, 1.5, c.theta))
    assert resumed is not None
    assert (resumed.d, resumed.theta, resumed.direction) == (1.5, 2.0, 1)


def test_blocked_detour_tries_the_other_side_then_gives_up() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, -1.0, 0)], 0.0)
    assert goal is not None
    inwards = p.on_status(status(goal, NavState.BLOCKED, 1.5, 0.0, "map: obstacle ahead"))
    assert inwards is not None
    assert inwards.d == pytest.approx(1.1)
    outwards = p.on_status(status(inwards, NavState.BLOCKED, 1.3, 0.0, "map: obstacle ahead"))
    assert outwards is not None
    assert outwards.d == pytest.approx(1.9)
    passing = p.on_status(status(outwards, NavState.REACHED, 1.9, 0.0))
    assert passing is not None
    assert passing.direction == -1  # the goal lies clockwise: pass that way
    assert passing.theta == pytest.approx(-0.8 / 1.9)
    assert p.on_status(status(passing, NavState.BLOCKED, 1.9, -0.1, "lidar")) is None
    assert p.gave_up == "lidar"


def test_no_room_inside_detours_outwards_and_short_pass_stops_at_goal() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(0.6, 0.1, 0)], 0.0)
    assert goal is not None
    detour = p.on_status(status(goal, NavState.BLOCKED, 0.6, 0.0, "lidar"))
    assert detour is not None
    assert detour.d == pytest.approx(1.0)
    passing = p.on_status(status(detour, NavState.REACHED, 1.0, 0.0))
    assert passing is not None
    assert passing.theta == pytest.approx(0.1)  # the goal is nearer than the pass arc


def test_invalid_goal_is_not_circumvented() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 1.0)], 0.0)
    assert goal is not None
    assert p.on_status(status(goal, NavState.BLOCKED, 1.5, 0.0, "invalid goal: far")) is None
    assert p.gave_up.startswith("invalid goal")


def test_plans_from_config(robot_config: Callable[..., RobotConfig]) -> None:
    steps = plan_from_config(robot_config(nav={"circle_steps": 4}), 1.5, 0.1)
    assert [w.d for w in steps] == [1.5] * 4
    assert [w.direction for w in steps] == [1] * 4
    assert [round(w.theta, 6) for w in steps] == [
        round(math.atan2(math.sin(0.1 + k * math.pi / 2), math.cos(0.1 + k * math.pi / 2)), 6)
        for k in range(1, 5)
    ]
    goals = plan_from_config(robot_config(nav={"goals": [[1.2, 90], [2.0, -45]]}), 1.5, 0.0)
    assert goals == [Waypoint(1.2, math.pi / 2, 0), Waypoint(2.0, -math.pi / 4, 0)]


def frames_at(d: float, theta: float) -> Frames:
    center = Pose2D(0.5, 0.5, 0.0)
    depart = depart_pose(Pose2D(1.5, 0.0, 0.0))
    robot = Pose2D(d * math.cos(theta), d * math.sin(theta), theta + math.pi / 2)
    tree = (
        FrameTree()
        .with_edge(MAP, CENTER, center)
        .with_edge(CENTER, DEPART, depart)
        .with_edge(MAP, BASE_LINK, center @ robot)
    )
    return Frames(0.0, tree)


async def test_plugin_starts_the_circle_when_the_centre_is_known_and_yields_to_the_operator(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"circle_steps": 8})
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    plugin = PlannerPlugin(robot)
    task = asyncio.create_task(plugin.run(ctx), name="test.planner")
    try:
        ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))  # replayed to the late subscriber
        async with asyncio.timeout(5):
            first = await goals.get()
        assert first.d == pytest.approx(1.5)
        assert first.theta == pytest.approx(math.pi / 4)
        assert first.direction == 1
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.5, 0.78, first.goal_id))
        async with asyncio.timeout(5):
            second = await goals.get()
        assert second.theta == pytest.approx(math.pi / 2)
        # The operator sends a goal: it replaces the plan; its REACHED ends it.
        operator = NavGoal(0.0, 1.0, 0.0, goal_id=(1 << 30) + 1)
        ctx.bus.publish(NAV_GOAL, operator)
        async with asyncio.timeout(5):
            assert await goals.get() == operator  # our own view of it
        # (the planner's goal task wakes before its status task: FIFO scheduling)
        blocked = NavStatus(0.0, NavState.BLOCKED, 1.5, 1.5, operator.goal_id, "lidar")
        ctx.bus.publish(NAV_STATUS, blocked)
        async with asyncio.timeout(5):
            detour = await goals.get()
        assert detour.d == pytest.approx(1.1)  # circumvents the operator's goal too
        # Stop: the detour is forgotten, its REACHED leads nowhere.
        ctx.bus.publish(NAV_STOP, NavStop(0.0))
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.1, 1.5, detour.goal_id))
        await asyncio.sleep(0)  # let those land before the next command (tasks per topic)
        again = NavGoal(0.0, 2.0, 0.0, goal_id=(1 << 30) + 2)
        ctx.bus.publish(NAV_GOAL, again)
        await asyncio.sleep(0)  # one pass of the loop: the planner's woken tasks run first
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.BLOCKED, 2.0, 1.0, again.goal_id, "x"))
        async with asyncio.timeout(5):
            assert await goals.get() == again
            nxt = await goals.get()
        assert (nxt.d, nxt.theta) == pytest.approx((1.6, 1.0))  # the new goal's detour
    finally:
        await cancel_and_wait(task)


def test_rebase_keeps_the_waypoints_places_and_reissues_the_goal() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 0.5, 1), Waypoint(1.5, 1.0, 1)], 0.0)
    assert goal is not None
    # The depart point moved 0.3 rad counter-clockwise about the centre: every θ is 0.3 less.
    again = p.rebase(0.3, 1.0)
    assert again is not None
    assert again.goal_id != goal.goal_id
    assert again.theta == pytest.approx(0.2)
    assert [w.theta for w in p.plan] == pytest.approx([0.2, 0.7])
    idle = planner()
    assert idle.rebase(0.3, 1.0) is None


async def test_plugin_rebases_its_plan_when_the_depart_point_is_adopted(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"circle_steps": 4})
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name="test.planner")
    try:
        robot_in_center = Pose2D(-1.5, 0.0, -math.pi / 2)
        own = depart_pose(robot_in_center)
        tree = (
            FrameTree()
            .with_edge(MAP, CENTER, Pose2D())
            .with_edge(CENTER, DEPART, own)
            .with_edge(MAP, BASE_LINK, robot_in_center)
        )
        ctx.bus.publish(FRAMES, Frames(0.0, tree))
        async with asyncio.timeout(5):
            first = await goals.get()
        assert first.theta == pytest.approx(math.pi / 2)
        # A merge makes us adopt a peer's depart point, a quarter turn further round.
        adopted = depart_pose(Pose2D(0.0, -1.5, 0.0))
        ctx.bus.publish(FRAMES, Frames(1.0, tree.with_edge(CENTER, DEPART, adopted)))
        async with asyncio.timeout(5):
            moved = await goals.get()
        # Same place: a quarter turn from our start is the adopted depart itself.
        assert moved.theta == pytest.approx(0.0, abs=1e-9)
        assert moved.d == pytest.approx(first.d)
    finally:
        await cancel_and_wait(task)
