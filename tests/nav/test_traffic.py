"""Robots sharing the circles: the traffic rules one by one, then whole fleets in simulated
time (the world's physics and lidar, the real nav plugin and planner of every robot, peers'
positions every 2 s as the exchange delivers them)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robotd.config import RobotConfig
from robotd.drivers.rplidar.protocol import Samples
from robotd.drivers.rplidar.revolutions import Revolution, revolution_to_scan
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameTree, Pose2D, depart_pose, wrap_angle
from robotd.messages import Frames, NavState, PeerState
from robotd.nav.planner.core import Planner, plan_from_config
from robotd.nav.plugin import NavPlugin
from robotd.nav.traffic import (
    FREE,
    Motion,
    PeerFix,
    PeerTrack,
    TrafficParams,
    counted,
    explains,
    lane_spacing,
    yield_to,
)
from robotd.plugins import PluginContext
from robotd.sim.scene import Box, Chair, Scene, load_scene, start_poses
from robotd.sim.world import World
from tests.sim.support import QUIET, box_room

PARAMS = TrafficParams(
    spacing=0.8,
    lane=0.53,
    follow_gain=0.5,
    peer_timeout_s=6.0,
    parked_s=20.0,
    still_m=0.05,
    body=0.18,
)


def at(d: float, phi: float) -> tuple[float, float]:
    return d * math.cos(phi), d * math.sin(phi)


def along(d: float, phi: float, rest: float = 10.0, direction: int = 1) -> Motion:
    return Motion(*at(d, phi), False, direction, rest)


def peer(name: str, d: float, phi: float, **kw: object) -> PeerFix:
    return PeerFix(name, *at(d, phi), **kw)  # type: ignore[arg-type]


def test_params_come_from_the_guards() -> None:
    from robotd.nav.config import NavConfig

    params = TrafficParams.from_config(NavConfig())
    assert params.lane == pytest.approx(0.30 + 0.18 + 0.05)
    assert NavConfig().circumvent_offset > params.lane  # a detour can pass a parked robot


def test_a_follower_slows_to_a_stop_at_the_spacing_behind_the_robot_ahead() -> None:
    limits = []
    for gap in (2.0, 1.2, 0.9, 0.8, 0.5):
        way = yield_to(along(1.5, 0.0), [peer("nevers", 1.5, gap / 1.5)], PARAMS, "lyon")
        limits.append(way.limit)
    assert limits[0] == math.inf or limits[0] > limits[1]
    assert limits[1] > limits[2] > 0.0
    assert limits[3] == limits[4] == 0.0
    assert yield_to(along(1.5, 0.0), [peer("nevers", 1.5, 0.5)], PARAMS, "lyon").peer == "nevers"


@pytest.mark.parametrize(
    ("where", "why"),
    [
        ((1.5, -0.4), "behind"),
        ((2.1, 0.4), "on another lane, outside"),
        ((0.9, 0.4), "on another lane, inside"),
    ],
)
def test_robots_behind_or_on_other_lanes_do_not_hold_it_up(
    where: tuple[float, float], why: str
) -> None:
    assert yield_to(along(1.5, 0.0), [peer("nevers", *where)], PARAMS, "lyon") == FREE, why


def test_a_goal_before_the_spacing_needs_no_room_beyond_it() -> None:
    ahead = [peer("nevers", 1.5, 1.2 / 1.5)]
    assert yield_to(along(1.5, 0.0, rest=0.3), ahead, PARAMS, "lyon") == FREE
    assert yield_to(along(1.5, 0.0, rest=0.6), ahead, PARAMS, "lyon").limit < math.inf


def test_a_stale_report_widens_only_for_a_peer_that_was_coming_closer() -> None:
    base = yield_to(along(1.5, 0.0), [peer("n", 1.5, 1.4 / 1.5, age=2.0)], PARAMS, "lyon")
    away = peer("n", 1.5, 1.4 / 1.5, vx=-0.1, vy=0.1, age=2.0)  # moving on, ccw
    towards = peer("n", 1.5, 1.4 / 1.5, vx=0.1, vy=-0.1, age=2.0)
    assert yield_to(along(1.5, 0.0), [away], PARAMS, "lyon").limit == base.limit
    assert yield_to(along(1.5, 0.0), [towards], PARAMS, "lyon").limit < base.limit


def test_joining_a_lane_stops_outside_it_next_to_a_robot_on_it() -> None:
    # A robot at d = 0.9 going out to 1.5; a robot on the 1.5 m lane 0.5 m of arc away.
    joining = Motion(*at(0.9, 0.0), True, 1, 0.6)
    on_lane = [peer("nevers", 1.5, 0.5 / 1.5)]
    way = yield_to(joining, on_lane, PARAMS, "lyon")
    assert way.limit == 0.0  # it stops lane + JOIN_MARGIN = 0.63 m short of that lane
    further = Motion(*at(0.6, 0.0), True, 1, 0.9)
    assert 0.0 < yield_to(further, on_lane, PARAMS, "lyon").limit < math.inf
    clear = [peer("nevers", 1.5, 1.0 / 1.5)]  # beyond the spacing along the lane
    assert yield_to(joining, clear, PARAMS, "lyon") == FREE
    # Already in the lane (nevers came along after it joined): it carries on.
    inside = Motion(*at(1.1, 0.0), True, 1, 0.4)
    assert yield_to(inside, on_lane, PARAMS, "lyon") == FREE
    # The robot on the lane never waits for the one joining: it is not on its lane yet.
    keeper = along(1.5, 0.5 / 1.5, direction=-1)
    assert yield_to(keeper, [peer("lyon", 0.6, 0.0)], PARAMS, "nevers") == FREE


def test_parked_and_silent_peers_are_not_traffic() -> None:
    fixes = [
        peer("moving", 1.5, 0.4),
        peer("parked", 1.5, 0.6, still_s=25.0),
        peer("silent", 1.5, 0.8, age=7.0),
    ]
    assert [p.name for p in counted(fixes, PARAMS)] == ["moving"]


def test_head_on_the_later_name_gives_way_and_the_other_waits() -> None:
    lyon = along(1.5, 0.0)  # counter-clockwise
    nevers = along(1.5, 0.4, direction=-1)  # clockwise, towards lyon
    lyon_heading = lyon.unit()
    nevers_heading = nevers.unit()
    at_lyon = peer("nevers", 1.5, 0.4, heading=nevers_heading)
    at_nevers = peer("lyon", 1.5, 0.0, heading=lyon_heading)
    a = yield_to(lyon, [at_lyon], PARAMS, "lyon")
    b = yield_to(nevers, [at_nevers], PARAMS, "nevers")
    assert (a.limit, b.limit) == (0.0, 0.0)
    assert (a.give_way, b.give_way) == (False, True)


def test_a_robot_joining_next_to_one_coming_along_the_lane_waits_and_does_not_give_way() -> None:
    """`--robots 6` on a 1.1 m circle: a robot coming back from a detour took the robot
    approaching along the lane behind its entry point for a head-on one and gave way."""
    joining = Motion(*at(1.7, 0.0), True, -1, 0.6)  # coming back in to 1.1 m
    behind = peer("lyon", 1.1, -0.5, heading=along(1.1, -0.5).unit())  # ccw, 30° behind
    way = yield_to(joining, [behind], PARAMS, "robot6")
    assert way.limit == 0.0
    assert not way.give_way  # lyon does not wait for it: it is outside lyon's lane


def test_the_lidar_guard_sees_a_known_robot_only_if_all_it_saw_is_robots() -> None:
    nevers = peer("nevers", 1.5, 0.0)
    on_it = np.array([[1.5 + 0.15, 0.0], [1.5, 0.15]])
    assert explains(on_it, [nevers], PARAMS) == "nevers"
    beside = np.array([[1.5, 0.15], [1.5, 0.6]])  # and a chair leg next to it
    assert explains(beside, [nevers], PARAMS) == ""
    moved_on = PeerFix("nevers", 1.5, 0.0, vx=0.0, vy=0.15, age=2.0)  # 0.3 m on since
    assert explains(np.array([[1.5, 0.4]]), [moved_on], PARAMS) == "nevers"
    assert explains(np.zeros((0, 2)), [nevers], PARAMS) == ""


def test_a_track_knows_velocity_heading_and_how_long_a_peer_stood_still() -> None:
    track = PeerTrack.first(10.0, 1.5, 0.0)
    track.report(12.0, 1.5, 0.3, 0.05)
    assert (track.vx, track.vy) == pytest.approx((0.0, 0.15))
    assert track.heading == pytest.approx((0.0, 1.0))
    for t in (14.0, 16.0, 18.0):
        track.report(t, 1.5, 0.31, 0.05)  # stopped (SLAM jitter)
    fix = track.fix("nevers", 19.0, math.pi / 2)  # its frame is a quarter turn from ours
    assert (fix.x, fix.y) == pytest.approx((-0.31, 1.5))
    assert fix.heading == pytest.approx((-1.0, 0.0))  # kept while it stands
    assert (fix.age, fix.still_s) == (1.0, 7.0)
    track.report(17.0, 9.0, 9.0, 0.05)  # older than what we have: ignored
    assert track.x == 1.5


@given(
    n=st.integers(2, 8),
    d=st.floats(0.8, 2.5),
    angles=st.lists(st.floats(0.0, 2 * math.pi), min_size=8, max_size=8),
)
def test_a_ring_of_robots_on_one_lane_never_waits_all_round(
    n: int, d: float, angles: list[float]
) -> None:
    """No deadlock: whatever their places, some robot on a shared lane may move."""
    phis = sorted(angles[:n])
    fixes = [peer(f"r{i}", d, phi) for i, phi in enumerate(phis)]
    limits = [
        yield_to(along(d, phis[i]), fixes[:i] + fixes[i + 1 :], PARAMS, f"r{i}").limit
        for i in range(n)
    ]
    assert max(limits) > 0.0
    assert lane_spacing(d, n, PARAMS) * n < 2 * math.pi * d


# -- fleets in simulated time ---------------------------------------------------------------

DT = 0.1
PEER_PERIOD_S = 2.0


@dataclass
class Member:
    name: str
    nav: NavPlugin
    ctx: PluginContext
    planner: Planner
    start_at: float
    depart: Pose2D
    travelled: float = 0.0
    last_phi: float | None = None
    waited: int = 0
    """Periods spent waiting for another robot."""


def frames_for(pose: Pose2D, depart: Pose2D, stamp: float) -> Frames:
    tree = (
        FrameTree()
        .with_edge(MAP, CENTER, Pose2D())
        .with_edge(CENTER, DEPART, depart)
        .with_edge(MAP, BASE_LINK, pose)
    )
    return Frames(stamp, tree)


def fly(
    scene: Scene,
    poses: Sequence[Pose2D],
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    *,
    delays: Sequence[float] = (),
    limit_s: float = 400.0,
) -> tuple[World, list[Member]]:
    """Every robot circles once from where it stands, each map frame the world's, all merged
    (rotation 0); returns when every mission ended (or at ``limit_s``)."""
    world = World(scene, len(poses), poses=poses, params=QUIET, seed=11)
    members = []
    for i, (name, pose) in enumerate(zip(world.names, poses, strict=True)):
        robot = robot_config(name=name, nav={"circle_steps": 8})
        nav = NavPlugin(robot)
        nav.merged = {other: 0.0 for other in world.names if other != name}
        planner = Planner(robot.nav.circumvent_offset, robot.nav.circumvent_pass, 0.36)
        depart = depart_pose(pose)
        delay = delays[i] if i < len(delays) else 0.0
        members.append(Member(name, nav, make_ctx(robot, name), planner, delay, depart))
    t = 0.0
    while t < limit_s:
        t += DT
        world.step_to(t)
        share = round(t / DT) % round(PEER_PERIOD_S / DT) == 0
        for i, m in enumerate(members):
            pose = world.pose(i)
            m.nav.frames = frames_for(pose, m.depart, t)
            m.nav.frames_rx = m.nav.pose_stamp = m.nav.odom_stamp = t
            m.nav.scan = scan_of(world, i, t)
            if share:
                for other in members:
                    if other is not m:
                        state = PeerState(m.name, t, 0, (0.0, 0.0), pose, m.depart, None)
                        other.nav.on_peer(state)
            phi = math.atan2(pose.y, pose.x)
            if m.last_phi is not None:
                m.travelled += wrap_angle(phi - m.last_phi)
            m.last_phi = phi
            if t >= m.start_at and not m.planner.plan:
                m.planner.locate(
                    math.hypot(pose.x, pose.y), phi, math.atan2(m.depart.y, m.depart.x)
                )
                plan = plan_from_config(m.nav.robot, math.hypot(pose.x, pose.y), phi, 0.0)
                goal = m.planner.set_plan(plan, t)
                assert goal is not None
                m.nav._on_goal(m.ctx, goal)
            cmd, status = m.nav.tick(t, DT)
            half = 0.115 * cmd.omega
            world.command(i, t, (cmd.v - half) * 1000.0, (cmd.v + half) * 1000.0)
            m.planner.locate(math.hypot(pose.x, pose.y), phi, math.atan2(m.depart.y, m.depart.x))
            m.waited += status.state is NavState.WAITING and status.reason.startswith("robot")
            goal = m.planner.on_status(status)
            if goal is not None:
                m.nav._on_goal(m.ctx, goal)
        if all(m.planner.completed or m.planner.gave_up for m in members):
            break
    return world, members


def scan_of(world: World, i: int, t: float) -> object:
    rev = world.revolution(i, t)
    n = rev.angles_deg.shape[0]
    start = np.zeros(n, dtype=np.bool_)
    start[0] = True
    samples = Samples(start, rev.quality, rev.angles_deg, rev.distances_mm)
    return revolution_to_scan(Revolution(t - DT, DT, samples), 0.0, 0.15, 12.0)


def assert_every_circle_done(world: World, members: list[Member]) -> None:
    for m in members:
        assert m.planner.completed, (m.name, m.planner.gave_up, m.planner.index)
        # Once round, no overshoot: the last goal is the start, passed by a few degrees.
        assert math.degrees(m.travelled) == pytest.approx(360.0, abs=5.0), m.name
    assert world.collisions == []


@pytest.mark.parametrize("n", [2, 4, 6])
def test_a_fleet_on_one_circle_completes_without_touching_whatever_its_start_order(
    n: int, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """`robotd sim --robots 6` ended with all six blocked, detours outwards into each other.
    Here the robots start at once or seconds apart (the later ones are caught up with),
    the front one last."""
    poses = start_poses((0.0, 0.0), n, 1.5, -90.0)
    delays = [2.5 * ((n - 1 - k) % n) for k in range(n)]
    world, members = fly(box_room(), poses, robot_config, make_ctx, delays=delays)
    assert_every_circle_done(world, members)


def test_robots_started_too_close_wait_their_turn(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    phis = [math.radians(a) for a in (-90.0, -62.0, -34.0, -6.0)]  # 0.73 m of arc apart
    poses = [Pose2D(*at(1.5, p), p + math.pi / 2) for p in phis]
    world, members = fly(box_room(), poses, robot_config, make_ctx)
    assert_every_circle_done(world, members)
    assert sum(m.waited for m in members) > 0


def test_a_fleet_detours_round_a_box_on_its_circle(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    box = Box(type="box", label="box", center=at(1.5, 1.2), size=(0.3, 0.3))
    poses = start_poses((0.0, 0.0), 3, 1.5, -90.0)
    world, members = fly(box_room(3.5, 3.0, box), poses, robot_config, make_ctx)
    assert_every_circle_done(world, members)
    assert all(m.planner.detours >= 1 for m in members)


def test_a_fleet_on_a_wide_circle_gets_round_a_chair_on_it_beside_the_pillars(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """A 2 m circle runs 0.24 m from the room's pillars (outward detours hit them and the
    walls) with a chair standing on it: detours take the free side, widen past the chair."""
    chair = Chair(type="chair", label="chair", center=at(2.0, math.radians(110.0)), angle_deg=10)
    room = load_scene("room")
    scene = Scene("wide", "", None, (0.0, 0.0), 2.0, -90.0, (*room.primitives, chair))
    poses = start_poses((0.0, 0.0), 4, 2.0, -90.0)
    world, members = fly(scene, poses, robot_config, make_ctx)
    assert_every_circle_done(world, members)
