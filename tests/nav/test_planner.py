"""The mission: the pure planner (sequence, detours, persistence), then the plugin on a bus."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

import pytest
import structlog

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameTree, Pose2D, depart_pose
from robotd.messages import CENTER as CENTER_TOPIC
from robotd.messages import (
    FRAMES,
    GYRO,
    MISSION,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    Frames,
    GyroStatus,
    MissionStatus,
    NavGoal,
    NavState,
    NavStatus,
    NavStop,
    SceneCenter,
)
from robotd.nav.planner.core import OPERATOR_STOP, Planner, Waypoint, plan_from_config
from robotd.nav.planner.plugin import STORE_NAME, PlannerPlugin
from robotd.plugins import PluginContext
from robotd.state import StateStore


def status(goal: NavGoal, state: NavState, reason: str = "") -> NavStatus:
    return NavStatus(0.0, state, math.nan, math.nan, goal.goal_id, reason)


def planner(here: tuple[float, float] = (1.5, 0.0), depart: float = 0.0) -> Planner:
    p = Planner(offset=0.4, pass_arc=0.8, min_d=0.36)
    p.locate(*here, depart)
    return p


def test_sequence_advances_on_reached_only_for_the_current_goal() -> None:
    p = planner()
    first = p.set_plan([Waypoint(1.5, 0.5, 1), Waypoint(1.5, 1.0, 1)], 0.0)
    assert first is not None
    assert (first.d, first.theta, first.direction, first.depart_bearing) == (1.5, 0.5, 1, 0.0)
    assert p.on_status(status(first, NavState.MOVING)) is None
    stale = NavStatus(0.0, NavState.REACHED, 1.5, 0.0, first.goal_id + 99)
    assert p.on_status(stale) is None
    assert p.mission(1.0).goals_reached == 0
    second = p.on_status(status(first, NavState.REACHED))
    assert second is not None
    assert second.theta == 1.0
    assert second.goal_id != first.goal_id
    assert p.on_status(status(second, NavState.REACHED)) is None  # plan done
    assert p.current_id == 0
    mission = p.mission(5.0)
    assert (mission.goals_reached, mission.goals_total, mission.completed) == (2, 2, True)
    assert mission.time_s(9.0) == 0.0  # finished at the last REACHED's stamp


def test_goals_are_places_sent_with_the_depart_they_are_measured_from() -> None:
    p = planner(depart=0.3)
    first = p.set_plan([Waypoint(1.5, 0.5, 1), Waypoint(1.5, 1.0, 1)], 0.0)
    assert first is not None
    assert first.theta == pytest.approx(0.2)
    assert first.depart_bearing == 0.3
    p.locate(1.5, 0.5, -0.4)  # the common depart point adopted: θ = 0 moved
    second = p.on_status(status(first, NavState.REACHED))
    assert second is not None
    assert second.theta == pytest.approx(1.4)  # the same place, measured from the new depart
    assert second.depart_bearing == -0.4


def test_blocked_goal_detours_outwards_passes_and_comes_back() -> None:
    p = planner(here=(1.5, 0.3))
    goal = p.set_plan([Waypoint(1.5, 2.0, 1)], 0.0)
    assert goal is not None
    a = p.on_status(status(goal, NavState.BLOCKED, "lidar: 4 returns"))
    assert a is not None
    assert (a.d, a.theta) == pytest.approx((1.9, 0.3))  # radius change outwards, same θ
    assert p.mission(0.0).detours == 1
    b = p.on_status(status(a, NavState.REACHED))
    assert b is not None
    assert b.d == pytest.approx(1.9)
    assert b.theta == pytest.approx(0.3 + 0.8 / 1.5)  # 0.8 m of the goal's circle, its way
    assert b.direction == 1
    c = p.on_status(status(b, NavState.REACHED))
    assert c is not None
    assert (c.d, c.theta) == pytest.approx((1.5, b.theta))  # come back
    p.locate(1.5, c.theta, 0.0)
    resumed = p.on_status(status(c, NavState.REACHED))
    assert resumed is not None
    assert (resumed.d, resumed.theta, resumed.direction) == (1.5, 2.0, 1)
    assert p.mission(0.0).goals_reached == 0


def test_blocked_coming_back_it_passes_on_passing_it_widens_then_the_other_side() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, -2.0, 0)], 0.0)
    assert goal is not None
    outwards = p.on_status(status(goal, NavState.BLOCKED, "map: obstacle ahead"))
    assert outwards is not None
    assert outwards.d == pytest.approx(1.9)
    p.locate(1.9, 0.0, 0.0)
    passing = p.on_status(status(outwards, NavState.REACHED))
    assert passing is not None
    assert passing.direction == -1  # the goal lies clockwise: pass that way
    assert passing.theta == pytest.approx(-0.8 / 1.5)
    p.locate(1.9, passing.theta, 0.0)
    back = p.on_status(status(passing, NavState.REACHED))
    assert back is not None
    p.locate(1.7, passing.theta, 0.0)  # coming back, the obstacle is there too
    further = p.on_status(status(back, NavState.BLOCKED, "lidar"))
    assert further is not None
    assert (further.d, further.theta) == pytest.approx((1.9, passing.theta - 0.8 / 1.5))
    p.locate(1.9, further.theta, 0.0)
    wider = further
    for d_off in (2.1, 2.3):  # passing is blocked: the obstacle is wider, step out
        wider = p.on_status(status(wider, NavState.BLOCKED, "lidar"))
        assert wider is not None
        assert (wider.d, wider.theta) == pytest.approx((d_off, further.theta))
        passing = p.on_status(status(wider, NavState.REACHED))
        assert passing is not None
        assert passing.theta == pytest.approx(further.theta - 0.8 / 1.5)
        wider = passing
    inwards = p.on_status(status(wider, NavState.BLOCKED, "lidar"))
    assert inwards is not None
    assert inwards.d == pytest.approx(1.1)  # the other side, from where it was first blocked
    assert p.on_status(status(inwards, NavState.BLOCKED, "lidar")) is None
    mission = p.mission(0.0)
    assert (mission.gave_up, mission.completed, mission.detours) == ("lidar", False, 2)


def test_having_given_up_it_tries_again_later_a_few_times() -> None:
    """What blocked both sides may have been robots that have moved on since."""
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 1.0, 1)], 0.0)
    for _ in range(p.max_retries + 1):
        assert goal is not None
        t = goal.stamp
        for _ in range(3):  # out blocked, the other side blocked: gives up
            nxt = p.on_status(NavStatus(t, NavState.BLOCKED, 1.5, 0.0, goal.goal_id, "lidar"))
            goal = nxt if nxt is not None else goal
        assert p.gave_up == "lidar"
        assert p.on_status(NavStatus(t + 1.0, NavState.BLOCKED, 1.5, 0.0, 0)) is None
        goal = p.on_status(NavStatus(t + p.retry_s, NavState.BLOCKED, 1.5, 0.0, 0))
    assert goal is None  # out of retries: waits for the operator
    assert p.mission(0.0).gave_up == "lidar"
    again = planner()
    goal = again.set_plan([Waypoint(1.5, 1.0, 1)], 0.0)
    for _ in range(3):
        assert goal is not None
        goal = again.on_status(status(goal, NavState.BLOCKED, "lidar")) or goal
    again.stop(1.0)  # the operator's stop ends the tries too
    assert again.on_status(NavStatus(100.0, NavState.IDLE, 1.5, 0.0, 0)) is None
    assert again.mission(100.0).gave_up == OPERATOR_STOP


def test_no_room_inside_detours_outwards_and_a_pass_beyond_goals_reaches_them() -> None:
    p = planner(here=(0.6, 0.0))
    goal = p.set_plan([Waypoint(0.6, 0.1, 1), Waypoint(0.6, 0.2, 1), Waypoint(0.6, 3.0, 1)], 0.0)
    assert goal is not None
    detour = p.on_status(status(goal, NavState.BLOCKED, "lidar"))
    assert detour is not None
    assert detour.d == pytest.approx(1.0)
    passing = p.on_status(status(detour, NavState.REACHED))
    assert passing is not None
    assert passing.theta == pytest.approx(0.8 / 0.6)  # past both near goals
    back = p.on_status(status(passing, NavState.REACHED))
    assert back is not None
    p.locate(0.6, passing.theta, 0.0)
    nxt = p.on_status(status(back, NavState.REACHED))
    assert nxt is not None
    assert nxt.theta == pytest.approx(3.0)
    assert p.mission(0.0).goals_reached == 2


def test_blocked_stepping_out_past_half_way_it_passes_where_it_is() -> None:
    """A chair inside the circle, a pillar outside it: the outward detour meets the pillar
    part-way out; the gap there is enough to pass."""
    p = planner(here=(1.5, 0.0))
    goal = p.set_plan([Waypoint(1.5, 1.5, 1)], 0.0)
    assert goal is not None
    out = p.on_status(status(goal, NavState.BLOCKED, "lidar"))
    assert out is not None
    assert out.d == pytest.approx(1.9)
    p.locate(1.72, 0.0, 0.0)  # 0.22 m out of 0.4: blocked by something outwards
    passing = p.on_status(status(out, NavState.BLOCKED, "lidar"))
    assert passing is not None
    assert (passing.d, passing.theta, passing.direction) == pytest.approx((1.72, 0.8 / 1.5, 1))
    assert p.mission(0.0).detours == 1
    p.locate(1.55, 0.0, 0.0)
    again = planner(here=(1.5, 0.0))
    goal = again.set_plan([Waypoint(1.5, 1.5, 1)], 0.0)
    assert goal is not None
    out = again.on_status(status(goal, NavState.BLOCKED, "lidar"))
    assert out is not None
    again.locate(1.55, 0.0, 0.0)  # hardly out: the other side
    inwards = again.on_status(status(out, NavState.BLOCKED, "lidar"))
    assert inwards is not None
    assert inwards.d == pytest.approx(1.1)


def test_an_obstacle_seen_outwards_is_passed_on_the_inside_first() -> None:
    p = planner(here=(2.0, 0.0))
    goal = p.set_plan([Waypoint(2.0, 1.0, 1)], 0.0)
    assert goal is not None
    blocked = NavStatus(0.0, NavState.BLOCKED, 2.0, 0.0, goal.goal_id, "lidar: 5", 1)
    inwards = p.on_status(blocked)
    assert inwards is not None
    assert inwards.d == pytest.approx(1.6)


def test_blocked_on_a_goal_it_has_just_passed_counts_it_reached() -> None:
    p = planner(here=(1.5, 0.51))
    goal = p.set_plan([Waypoint(1.5, 0.5, 1), Waypoint(1.5, 1.0, 1)], 0.0)
    assert goal is not None
    nxt = p.on_status(status(goal, NavState.BLOCKED, "lidar"))
    assert nxt is not None
    assert nxt.theta == 1.0
    assert p.mission(0.0).detours == 0


def test_invalid_goal_is_not_circumvented() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 1.0)], 0.0)
    assert goal is not None
    assert p.on_status(status(goal, NavState.BLOCKED, "invalid goal: far")) is None
    assert p.gave_up.startswith("invalid goal")


def test_stop_ends_the_mission_and_an_operator_goal_starts_another() -> None:
    p = planner()
    goal = p.set_plan([Waypoint(1.5, 1.0, 1)], 0.0)
    assert goal is not None
    p.stop(3.0)
    assert p.on_status(status(goal, NavState.REACHED)) is None
    mission = p.mission(4.0)
    assert (mission.gave_up, mission.completed, mission.time_s(9.0)) == (OPERATOR_STOP, False, 3.0)
    p.adopt(NavGoal(5.0, 2.0, 0.5, goal_id=(1 << 30) + 1), 5.0)
    mission = p.mission(5.0)
    assert (mission.goals_reached, mission.goals_total, mission.gave_up) == (0, 1, "")


def test_the_mission_survives_a_restart_with_its_detour() -> None:
    p = planner(here=(1.5, 0.3), depart=0.2)
    goal = p.set_plan([Waypoint(1.5, 1.0, 1), Waypoint(1.5, 2.0, 1)], 100.0)
    assert goal is not None
    goal = p.on_status(status(goal, NavState.REACHED))
    assert goal is not None
    detour = p.on_status(status(goal, NavState.BLOCKED, "lidar"))
    assert detour is not None
    saved = p.to_state(130.0, 1_000_030.0)
    # The daemon restarts 10 s later: a new process, a new planner, the same robot.
    again = planner(here=(1.1, 0.3), depart=-1.0)
    again.load_state(saved, 500.0, 1_000_040.0)
    assert (again.index, again.detour, again.side, again.detours) == (1, p.detour, 1, 1)
    assert again.started == pytest.approx(500.0 - 40.0)
    first = again.resume(500.0)
    assert first is not None
    assert (first.d, first.depart_bearing) == (pytest.approx(1.9), -1.0)
    assert first.theta == pytest.approx(0.3 + 1.0)  # the detour's place, from the new depart


@pytest.mark.parametrize(
    "broken",
    [
        {"plan": "all of it"},
        {"plan": [[1.5, 0.0]]},
        {"plan": [[-1.0, 0.0, 1]]},
        {"index": 7},
        {"tried": [3]},
        {"started": "yesterday"},
        {"detours": float("nan")},
    ],
)
def test_a_broken_saved_mission_is_refused_whole(broken: dict[str, object]) -> None:
    p = planner()
    assert p.set_plan([Waypoint(1.5, 1.0, 1)], 0.0) is not None
    saved = {**p.to_state(1.0, 10.0), **broken}
    fresh = planner()
    with pytest.raises(ValueError, match=r"\w+: "):  # names the field
        fresh.load_state(saved, 1.0, 10.0)
    assert fresh.plan == []


def test_plans_from_config(robot_config: Callable[..., RobotConfig]) -> None:
    steps = plan_from_config(robot_config(nav={"circle_steps": 4}), 1.5, 0.1, 2.0)
    assert [w.d for w in steps] == [1.5] * 4
    assert [w.direction for w in steps] == [1] * 4
    assert [round(w.phi, 6) for w in steps] == [
        round(math.atan2(math.sin(0.1 + k * math.pi / 2), math.cos(0.1 + k * math.pi / 2)), 6)
        for k in range(1, 5)
    ]
    goals = plan_from_config(robot_config(nav={"goals": [[1.2, 90], [2.0, -45]]}), 1.5, 0.0, 0.5)
    assert goals == [
        Waypoint(1.2, pytest.approx(math.pi / 2 + 0.5), 0),
        Waypoint(2.0, pytest.approx(-math.pi / 4 + 0.5), 0),
    ]


# -- the plugin on a bus ------------------------------------------------------------------

GYRO_NOT_AWAITED = {"base": {"gyro_calibration_s": 0.0}}
"""The tests below drive no base: their missions depart without a gyro calibration."""


def frames_at(
    d: float, theta: float, depart_at: float = 0.0, center_at: tuple[float, float] = (0.5, 0.5)
) -> Frames:
    """The tree with the robot at (d, θ) about a centre at map ``center_at``, its depart
    point on the circle at bearing ``depart_at``."""
    center = Pose2D(*center_at, 0.0)
    depart = depart_pose(Pose2D(1.5 * math.cos(depart_at), 1.5 * math.sin(depart_at), 0.0))
    phi = depart_at + theta
    robot = Pose2D(d * math.cos(phi), d * math.sin(phi), phi + math.pi / 2)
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
    robot = robot_config(nav={"circle_steps": 8}, devices=GYRO_NOT_AWAITED)
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    missions = ctx.bus.subscribe(MISSION, "queue")
    plugin = PlannerPlugin(robot)
    task = asyncio.create_task(plugin.run(ctx), name="test.planner")
    try:
        ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))  # replayed to the late subscriber
        async with asyncio.timeout(5):
            first = await goals.get()
            started = await missions.get()
        assert (started.goals_reached, started.goals_total, started.completed) == (0, 8, False)
        assert first.d == pytest.approx(1.5)
        assert first.theta == pytest.approx(math.pi / 4)
        assert first.direction == 1
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.5, 0.78, first.goal_id))
        async with asyncio.timeout(5):
            second = await goals.get()
            assert (await missions.get()).goals_reached == 1
        assert second.theta == pytest.approx(math.pi / 2)
        # The operator sends a goal: it replaces the plan; a block leads to its detour.
        operator = NavGoal(0.0, 1.0, 0.0, goal_id=(1 << 30) + 1)
        ctx.bus.publish(NAV_GOAL, operator)
        async with asyncio.timeout(5):
            assert await goals.get() == operator  # our own view of it
            assert (await missions.get()).goals_total == 1
        blocked = NavStatus(0.0, NavState.BLOCKED, 1.5, 1.5, operator.goal_id, "lidar")
        async with asyncio.timeout(5):
            while (detour := goals.get_nowait()) is None:
                ctx.bus.publish(NAV_STATUS, blocked)  # nav repeats it every period
                await asyncio.sleep(0.01)
        assert detour.d == pytest.approx(1.5 + robot.nav.circumvent_offset)  # detours it too
        # Stop: the detour is forgotten, its REACHED leads nowhere.
        ctx.bus.publish(NAV_STOP, NavStop(0.0))
        async with asyncio.timeout(5):
            while (m := await missions.get()).gave_up != OPERATOR_STOP:
                pass
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.1, 1.5, detour.goal_id))
        await asyncio.sleep(0.05)
        assert goals.get_nowait() is None
        assert m.goals_reached == 0
    finally:
        await cancel_and_wait(task)


async def test_plugin_sends_nothing_when_the_depart_point_is_adopted(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """The goal under way was pinned to its depart bearing: nothing to re-send, no lap."""
    robot = robot_config(nav={"circle_steps": 4}, devices=GYRO_NOT_AWAITED)
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name="test.planner")
    try:
        ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))
        async with asyncio.timeout(5):
            first = await goals.get()
        assert first.theta == pytest.approx(math.pi / 2)
        # A merge makes us adopt a peer's depart point, a quarter turn further round.
        ctx.bus.publish(FRAMES, frames_at(1.5, -math.pi / 2, depart_at=math.pi / 2))
        await asyncio.sleep(0.05)
        assert goals.get_nowait() is None
        ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.5, 0.0, first.goal_id))
        async with asyncio.timeout(5):
            second = await goals.get()
        # Half a turn from our start, measured from the adopted depart.
        assert second.theta == pytest.approx(math.pi / 2)
        assert second.depart_bearing == pytest.approx(math.pi / 2)
    finally:
        await cancel_and_wait(task)


async def test_the_operators_centre_after_a_stop_or_elsewhere_starts_a_new_circle(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """The station's bench: a re-click after an operator stop did not move the robot (the
    planner started its circle on the first centre only). A centre clicked after the mission
    ended, or one clicked elsewhere, starts a new circle about it; the same centre clicked
    again while circling leaves the mission alone."""
    robot = robot_config(nav={"circle_steps": 4}, devices=GYRO_NOT_AWAITED)
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    missions = ctx.bus.subscribe(MISSION, "queue")
    task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name="test.planner")
    try:
        ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))
        async with asyncio.timeout(5):
            first = await goals.get()
        ctx.bus.publish(CENTER_TOPIC, SceneCenter(0.0, 0.5, 0.5))  # clicked again, circling
        ctx.bus.publish(FRAMES, frames_at(1.5, 0.2))
        await asyncio.sleep(0.05)
        assert goals.get_nowait() is None
        ctx.bus.publish(NAV_STOP, NavStop(0.0))
        async with asyncio.timeout(5):
            while (await missions.get()).gave_up != OPERATOR_STOP:
                pass
        ctx.bus.publish(CENTER_TOPIC, SceneCenter(0.0, 0.5, 0.5))  # the same centre, stopped
        ctx.bus.publish(FRAMES, frames_at(1.2, 0.3))
        async with asyncio.timeout(5):
            again = await goals.get()
            while (m := await missions.get()).gave_up:
                pass
        assert again.goal_id != first.goal_id
        assert again.d == pytest.approx(1.2)  # the radius where it stands now
        assert (m.goals_reached, m.goals_total) == (0, 4)
        # A centre elsewhere while circling: the frames still show the old one at first.
        ctx.bus.publish(CENTER_TOPIC, SceneCenter(0.0, 2.0, 0.5))
        ctx.bus.publish(FRAMES, frames_at(1.2, 0.4))
        await asyncio.sleep(0.05)
        assert goals.get_nowait() is None
        ctx.bus.publish(FRAMES, frames_at(1.0, 0.0, center_at=(2.0, 0.5)))
        async with asyncio.timeout(5):
            moved = await goals.get()
        assert moved.d == pytest.approx(1.0)
        assert moved.theta == pytest.approx(math.pi / 2)
    finally:
        await cancel_and_wait(task)


async def test_a_restarted_planner_resumes_its_saved_mission(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    robot = robot_config(nav={"circle_steps": 4}, devices=GYRO_NOT_AWAITED)
    for attempt in ("first", "restarted"):
        ctx = make_ctx(robot, "planner")
        goals = ctx.bus.subscribe(NAV_GOAL, "queue")
        missions = ctx.bus.subscribe(MISSION, "queue")
        task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name=f"test.{attempt}")
        try:
            ctx.bus.publish(FRAMES, frames_at(1.5, 0.0 if attempt == "first" else 1.5))
            async with asyncio.timeout(5):
                goal = await goals.get()
            if attempt == "first":
                assert goal.theta == pytest.approx(math.pi / 2)
                ctx.bus.publish(NAV_STATUS, NavStatus(0.0, NavState.REACHED, 1.5, 1.5, 1))
                async with asyncio.timeout(5):
                    goal = await goals.get()
                assert abs(goal.theta) == pytest.approx(math.pi)
            else:  # the same robot, a new daemon: it carries on to its second goal
                assert abs(goal.theta) == pytest.approx(math.pi)
                mission = await missions.get()
                assert (mission.goals_reached, mission.goals_total) == (1, 4)
        finally:
            await cancel_and_wait(task)
            ctx.bus.publish(FRAMES, Frames(0.0))  # the next daemon's bus starts empty
    saved = StateStore(robot.state_dir / "state").load_json(STORE_NAME)
    assert saved is not None
    assert saved["index"] == 1


async def test_giving_up_is_one_line_and_a_stop_ends_it(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """Issue 14: "cannot get around the obstacle" came at 10 Hz (1,943 lines in 194 s),
    once for every BLOCKED status navigation repeats, and `robotd ctl stop` did not end it."""
    robot = robot_config(nav={"circle_steps": 4}, devices=GYRO_NOT_AWAITED)
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    missions = ctx.bus.subscribe(MISSION, "queue")
    task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name="test.planner")
    with structlog.testing.capture_logs() as logs:
        try:
            ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))
            async with asyncio.timeout(5):
                goal = await goals.get()
                for _ in range(2):  # inwards, then outwards: both blocked
                    blocked = NavStatus(0.0, NavState.BLOCKED, 1.5, 0.0, goal.goal_id, "lidar")
                    ctx.bus.publish(NAV_STATUS, blocked)
                    goal = await goals.get()
                blocked = NavStatus(0.0, NavState.BLOCKED, 1.5, 0.0, goal.goal_id, "lidar: 4")
                for _ in range(100):  # nav says so every period
                    ctx.bus.publish(NAV_STATUS, blocked)
                    await asyncio.sleep(0)
                while not (await missions.get()).gave_up:
                    pass
                ctx.bus.publish(NAV_STOP, NavStop(time.monotonic()))
                for _ in range(100):
                    ctx.bus.publish(NAV_STATUS, blocked)
                    await asyncio.sleep(0)
        finally:
            await cancel_and_wait(task)
    gave_up = [e for e in logs if e["event"] == "cannot get around the obstacle"]
    assert len(gave_up) == 1
    assert gave_up[0]["log_level"] == "warning"
    last: MissionStatus | None = ctx.bus.latest(MISSION)
    assert last is not None
    assert (last.detours, last.gave_up, last.completed) == (2, OPERATOR_STOP, False)


async def test_a_new_mission_departs_once_the_gyro_is_calibrated_not_before(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """round_hall: robots set off a second after start, their gyro's bias unmeasured, and
    turned their maps by it all the way round. The centre is known, but the mission waits
    while the base stands and measures it."""
    robot = robot_config(nav={"circle_steps": 4})
    ctx = make_ctx(robot, "planner")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    missions = ctx.bus.subscribe(MISSION, "queue")
    task = asyncio.create_task(PlannerPlugin(robot).run(ctx), name="test.planner")
    try:
        for calibrated in (False, True):
            ctx.bus.publish(GYRO, GyroStatus(0.0, 2e-4, 4.0, calibrated))
            for _ in range(5):
                ctx.bus.publish(FRAMES, frames_at(1.5, 0.0))
                await asyncio.sleep(0.02)
            if not calibrated:
                assert goals.get_nowait() is None
                assert missions.get_nowait() is None
        async with asyncio.timeout(5):
            first = await goals.get()
            assert (await missions.get()).goals_total == 4
        assert first.theta == pytest.approx(math.pi / 2)
    finally:
        await cancel_and_wait(task)
