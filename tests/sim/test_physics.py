"""Drive physics: ticks and heading, bumpers and stops, ground truth, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.frames import Pose2D
from robotd.sim import physics as ph
from robotd.sim.raycast import disc_clearance
from robotd.sim.scene import Arc, Circle, Polyline, Scene, Segment, load_scene, start_poses
from robotd.sim.truth import read_truth
from robotd.sim.world import World, WorldParams
from tests.sim.support import QUIET, box_room

TICKS_PER_M = 11724.41658
RADIUS = 0.177


def test_straight_drive_counts_the_expected_ticks() -> None:
    world = World(box_room(), poses=[Pose2D(-2.0, 0.0, 0.0)], params=QUIET)
    base = world.base(0)
    base.command(0.0, 200.0, 200.0)
    base.command(5.0, 0.0, 0.0)
    assert world.pose_at(0, 0.0) == world.start_poses[0]
    fb = base.feedback(6.0)
    # Symmetric 1 m/s² ramps: 0.2 m/s for 5 s is 1 m.
    assert world.pose(0).x == pytest.approx(-1.0, abs=0.002)
    assert world.pose_at(0, 6.0) == world.pose(0)
    assert -2.0 < world.pose_at(0, 3.0).x < -1.0
    assert world.pose(0).y == pytest.approx(0.0, abs=1e-9)
    assert fb.left_ticks == fb.right_ticks
    assert fb.left_ticks == pytest.approx(TICKS_PER_M, abs=25)
    assert fb.heading_rad == pytest.approx(0.0, abs=1e-9)
    assert fb.bumper == 0


def test_spin_turns_the_heading_and_the_gyro() -> None:
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.5)], params=QUIET)
    base = world.base(0)
    base.command(0.0, -115.0, 115.0)  # ω = 2·0.115/0.23 = 1 rad/s
    mid = base.feedback(1.0)
    assert mid.rate_rad_s == pytest.approx(1.0, abs=1e-6)
    base.command(1.5, 0.0, 0.0)
    fb = base.feedback(3.0)
    turned = fb.heading_rad  # the gyro starts at 0 at power-on
    assert turned == pytest.approx(1.5, abs=0.01)
    assert world.pose(0).theta == pytest.approx(0.5 + turned, abs=1e-9)
    assert math.hypot(world.pose(0).x, world.pose(0).y) < 1e-9
    assert abs(fb.left_ticks + fb.right_ticks) <= 1  # floor quantisation
    wheel_travel = turned * 0.230 / 2
    assert fb.right_ticks == pytest.approx(wheel_travel * TICKS_PER_M, abs=2)


def test_slip_and_gyro_drift_make_odometry_differ_from_truth() -> None:
    world = World(box_room(), poses=[Pose2D(-2.0, 0.0, 0.0)], seed=1)
    base = world.base(0)
    assert base.feedback(30.0).left_ticks == 0  # standing still counts nothing
    drift = base.feedback(30.0).heading_rad
    assert 0.0 < abs(drift) < 0.1
    base.command(30.0, 200.0, 200.0)
    base.command(40.0, 0.0, 0.0)
    fb = base.feedback(41.0)
    travelled = world.pose(0).x + 2.0
    encoders = 0.5 * (fb.left_ticks + fb.right_ticks) / TICKS_PER_M
    assert 0.0005 < abs(travelled - encoders) < 0.1


def test_driving_into_a_wall_presses_the_centre_bumper_and_stops() -> None:
    world = World(box_room(), poses=[Pose2D(2.8, 0.0, 0.0)], params=QUIET)
    base = world.base(0)
    base.command(0.0, 200.0, 200.0)
    fb = base.feedback(5.0)
    assert fb.bumper == ph.BUMPER_CENTRE
    gap = 3.5 - RADIUS - world.pose(0).x
    assert 0.0 <= gap < 0.001
    assert base.feedback(6.0).left_ticks == fb.left_ticks  # stalled
    assert [(c.robot, c.hit, c.bumper) for c in world.collisions] == [
        ("lyon", "wall", ph.BUMPER_CENTRE)
    ]
    assert world.collisions[0].t == pytest.approx((3.5 - RADIUS - 2.8 + 0.02) / 0.2, abs=0.05)
    base.command(6.0, -100.0, -100.0)
    assert base.feedback(7.0).bumper == 0
    assert world.pose(0).x < 3.5 - RADIUS - 0.05


@pytest.mark.parametrize(
    ("heading_deg", "expected"),
    [(30.0, ph.BUMPER_LEFT), (-30.0, ph.BUMPER_RIGHT), (0.0, 0)],
)
def test_bumper_sector_follows_the_contact_direction(heading_deg: float, expected: int) -> None:
    # A wall along y = 0.5 hit with the robot's left, right or (reversing) back.
    wall = Segment(type="segment", label="rail", a=(-3.0, 0.5), b=(3.0, 0.5))
    heading = math.radians(heading_deg)
    if expected == ph.BUMPER_RIGHT:
        heading += math.pi  # drive towards +y with the wall on the right
    if expected == 0:
        heading = -math.pi / 2  # reverse into it
    world = World(box_room(3.5, 3.0, wall), poses=[Pose2D(0.0, 0.0, heading)], params=QUIET)
    speed = -150.0 if expected == 0 else 150.0
    world.command(0, 0.0, speed, speed)
    fb = world.feedback(0, 6.0)
    assert fb.bumper == expected
    assert 0.5 - world.pose(0).y - RADIUS >= 0.0
    assert world.collisions
    assert world.collisions[0].hit == "rail"


def test_robots_collide_with_each_other_without_overlapping() -> None:
    poses = [Pose2D(-0.6, 0.0, 0.0), Pose2D(0.6, 0.0, math.pi)]
    world = World(box_room(), poses=poses, params=QUIET)
    for i in range(2):
        world.command(i, 0.0, 150.0, 150.0)
    for i in range(2):
        assert world.feedback(i, 6.0).bumper == ph.BUMPER_CENTRE
    gap = world.pose(1).x - world.pose(0).x - 2 * RADIUS
    assert 0.0 <= gap < 0.002
    assert {(c.robot, c.hit) for c in world.collisions} == {
        ("lyon", "robot:nevers"),
        ("nevers", "robot:lyon"),
    }


def test_start_inside_an_obstacle_is_refused() -> None:
    with pytest.raises(ValueError, match="wall"):
        World(box_room(), poses=[Pose2D(3.4, 0.0, 0.0)])
    with pytest.raises(ValueError, match="robot:nevers"):
        World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0), Pose2D(0.2, 0.0, 0.0)])


def test_stepping_in_one_go_or_in_small_steps_is_identical() -> None:
    scene = load_scene("two_chairs")
    a, b = World(scene, seed=9), World(scene, seed=9)
    for w in (a, b):
        for i in range(3):
            w.command(i, 0.0, 180.0, 210.0)
        w.command(2, 4.0, 300.0, -300.0)
    a.step_to(9.0)
    for k in range(1, 9001):
        b.step_to(k * 0.001)
    for i in range(3):
        assert a.pose(i) == b.pose(i)
        assert a.feedback(i, 9.0) == b.feedback(i, 9.0)
    assert np.array_equal(a.trajectory()[1], b.trajectory()[1])
    c = World(scene, seed=10)
    for i in range(3):
        c.command(i, 0.0, 180.0, 210.0)
    c.step_to(9.0)
    assert c.feedback(0, 9.0) != a.feedback(0, 9.0)


def test_late_commands_and_old_reads() -> None:
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=WorldParams(history_s=1.0))
    world.step_to(3.0)
    world.command(0, 2.0, 100.0, 100.0)
    assert world.late_commands == 1
    with pytest.raises(ValueError, match="older"):
        world.feedback(0, 1.0)
    assert world.feedback(0, 2.5).left_ticks == 0  # history is not rewritten


def test_truth_log_records_poses_and_collisions(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    with World(box_room(), poses=[Pose2D(2.8, 0.0, 0.0)], truth_path=path, seed=2) as world:
        world.command(0, 0.0, 200.0, 200.0)
        world.step_to(5.0)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines[0]["type"] == "header"
    assert lines[0]["robots"][0]["name"] == "lyon"
    truth = read_truth(path)
    assert truth.poses.shape == (101, 1, 3)  # 20 Hz for 5 s, both ends
    np.testing.assert_allclose(np.diff(truth.times), 0.05)
    assert truth.poses[0, 0].tolist() == [2.8, 0.0, 0.0]
    assert [c["hit"] for c in truth.collisions] == ["wall"]
    assert truth.collisions[0]["bumper"] == ph.BUMPER_CENTRE
    _t, poses = world.trajectory()
    np.testing.assert_allclose(poses, truth.poses)


def test_clicked_centre_lands_in_each_robots_map_frame() -> None:
    scene = load_scene("room")
    world = World(scene, seed=4)
    for i, start in enumerate(world.start_poses):
        cx, cy = world.center_in_map(i)
        back = start.apply(np.array([cx, cy]))
        np.testing.assert_allclose(back, world.clicked_centers[i])
        # The centre is on each robot's left, about one radius away.
        assert abs(cx) < 0.15
        assert cy == pytest.approx(1.5, abs=0.15)


def test_non_finite_commands_are_refused() -> None:
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="non-finite"):
        world.command(0, 0.0, float("nan"), 0.0)
    with pytest.raises(IndexError):
        world.command(1, 0.0, 10.0, 10.0)
    world.command(0, -1.0, 0.0, 0.0)  # before the world's start: not late
    assert world.late_commands == 0
    world.command(0, 0.0, 5000.0, -5000.0)  # clamped to the motors' 0.7 m/s
    one_second = world.feedback(0, 3.0).left_ticks - world.feedback(0, 2.0).left_ticks
    assert one_second == pytest.approx(0.7 * TICKS_PER_M, abs=2)


def test_truth_in_each_robots_map_frame(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    with World(load_scene("room"), truth_path=path, params=QUIET) as world:
        for i in range(3):
            world.command(i, 0.0, 100.0, 100.0)
        world.step_to(2.0)
    truth = read_truth(path)
    at = truth.pose_at(1, [0.0, 1.025, 2.0])
    assert at[0].tolist() == pytest.approx([*world.start_poses[1].as_array()[:2], at[0, 2]])
    in_map = truth.in_map_frame(1, at)
    # Straight ahead in its own map frame: x grows, y and heading stay 0.
    assert in_map[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert in_map[2, 0] == pytest.approx(world.feedback(1, 2.0).left_ticks / TICKS_PER_M, abs=1e-3)
    assert in_map[1:, 1:] == pytest.approx(np.zeros((2, 2)), abs=1e-9)


wheel = st.floats(-500.0, 500.0)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.0, 6.0), st.integers(0, 2), wheel, wheel), min_size=1, max_size=8
    ),
    st.integers(0, 3),
)
def test_no_command_sequence_makes_robots_overlap_anything(
    commands: list[tuple[float, int, float, float]], seed: int
) -> None:
    # A cramped room, so that most command sequences end against something.
    post = Circle(type="circle", label="post", center=(0.0, 0.0), radius=0.1)
    scene = box_room(0.9, 0.9, post)
    world = World(scene, seed=seed, poses=start_poses((0.0, 0.0), 3, 0.45))
    geo = world.geometry
    for t, i, left, right in sorted(commands):
        world.step_to(t)
        world.command(i, t, left, right)
    for k in range(1, 161):
        world.step_to(k * 0.05)
        xy = np.array([world.pose(i).as_array()[:2] for i in range(3)])
        for i in range(3):
            gap = disc_clearance(
                *xy[i], RADIUS, geo.solid_segments, geo.solid_circles, geo.solid_arcs
            )[0]
            assert gap >= 0.0
            for j in range(i):
                assert np.linalg.norm(xy[i] - xy[j]) >= 2 * RADIUS


def test_true_merge_angle_maps_peer_centre_frame_into_ours(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    World(load_scene("room"), truth_path=path, seed=1).close()
    truth = read_truth(path)
    world_point = np.array([0.7, -0.4])
    centre = np.zeros(2)

    def in_centre_frame(i: int) -> np.ndarray:
        # Centre frame: at the centre, rotated like robot i's map, i.e. its start pose.
        start = truth.start(i)
        return Pose2D(*centre, start.theta).inverse().apply(world_point)

    for ours in range(3):
        for peer in range(3):
            psi = truth.merge_angle(ours, peer)
            rotated = Pose2D(0.0, 0.0, psi).apply(in_centre_frame(peer))
            np.testing.assert_allclose(rotated, in_centre_frame(ours), atol=1e-12)
    assert truth.merge_angle(0, 1) == pytest.approx(2 * math.pi / 3)


def round_room(radius: float = 2.0) -> Scene:
    wall = Arc(type="arc", label="wall", center=(0.0, 0.0), radius=radius)
    return Scene("round", "test round room", None, (0.0, 0.0), 1.0, -90.0, (wall,))


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, -120.0])
def test_driving_into_a_round_wall_stops_at_it(heading_deg: float) -> None:
    heading = math.radians(heading_deg)
    world = World(round_room(), poses=[Pose2D(0.3, -0.2, heading)], params=QUIET)
    world.command(0, 0.0, 250.0, 250.0)
    fb = world.feedback(0, 12.0)
    assert fb.bumper == ph.BUMPER_CENTRE
    gap = 2.0 - RADIUS - math.hypot(world.pose(0).x, world.pose(0).y)
    assert 0.0 <= gap < 0.002
    assert [c.hit for c in world.collisions] == ["wall"]


def test_the_inner_corner_of_an_l_shaped_room_stops_the_robot() -> None:
    # An L: the square (-3, -3)..(3, 3) without its upper right quarter (0, 0)..(3, 3).
    points = [(-3.0, -3.0), (3.0, -3.0), (3.0, 0.0), (0.0, 0.0), (0.0, 3.0), (-3.0, 3.0)]
    wall = Polyline(type="polyline", label="wall", closed=True, points=points)
    scene = Scene("l", "test L room", None, (-1.0, -1.0), 1.0, -90.0, (wall,))
    # Heading diagonally at the re-entrant corner (0, 0) from the lower right arm.
    world = World(scene, poses=[Pose2D(1.5, -1.5, math.radians(135.0))], params=QUIET)
    world.command(0, 0.0, 200.0, 200.0)
    world.feedback(0, 15.0)
    x, y = world.pose(0).x, world.pose(0).y
    assert [c.hit for c in world.collisions] == ["wall"]
    assert -RADIUS - 0.002 < y <= -RADIUS  # stopped below the wall y = 0 (x > 0 there)
    assert x == pytest.approx(-y, abs=1e-6)
    geo = world.geometry
    assert disc_clearance(x, y, RADIUS, geo.solid_segments, geo.solid_circles, geo.solid_arcs)[
        0
    ] == pytest.approx(0.0, abs=0.002)


def test_a_truth_log_cut_short_by_a_kill_is_read_up_to_its_last_whole_line(
    tmp_path: Path,
) -> None:
    path = tmp_path / "truth.jsonl"
    with World(load_scene("round_small"), truth_path=path, params=QUIET) as world:
        world.command(0, 0.0, 100.0, 100.0)
        world.step_to(2.0)
    whole = read_truth(path)
    text = path.read_text()
    path.write_text(text + '{"type": "poses", "t": 2.05, "po')
    cut = read_truth(path)
    assert cut.names == whole.names == ["lyon", "nevers", "auckland"]
    np.testing.assert_array_equal(cut.poses, whole.poses)
    path.write_text('{"type": "po\n' + text)
    with pytest.raises(json.JSONDecodeError):
        read_truth(path)
