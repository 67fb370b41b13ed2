"""The simulated RPLidar: ranges match the geometry, clockwise angles, robots as shafts."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from robotd.frames import Pose2D
from robotd.sim.scene import Arc, Circle, Scene, load_scene
from robotd.sim.world import LidarModel, World, WorldParams
from tests.sim.support import QUIET, box_room


def box_distance(world_angle: np.ndarray, x: float, y: float, hx: float, hy: float) -> np.ndarray:
    """Distance from (x, y) inside an axis-aligned box to its walls along each angle."""
    c, s = np.cos(world_angle), np.sin(world_angle)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (hx - x) / c, (-hx - x) / c)
        ty = np.where(s > 0, (hy - y) / s, (-hy - y) / s)
    return np.minimum(np.abs(tx), np.abs(ty))


def test_robot_at_centre_sees_the_walls_at_their_distances() -> None:
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    assert world.lidar(0).scan_rate_hz == 5.5
    assert rev.angles_deg.shape == (360,)
    assert np.all((rev.angles_deg >= 0) & (rev.angles_deg < 360))
    assert np.all(np.diff(rev.angles_deg) > 0)
    expected = box_distance(-np.radians(rev.angles_deg), 0.0, 0.0, 3.5, 3.0)
    np.testing.assert_allclose(rev.distances_mm, expected * 1000.0, atol=1e-6)
    assert np.all(rev.quality == 47)
    # Forward 3.5 m; clockwise 90° is the robot's right (-y), 3 m.
    nearest = {a: int(np.argmin(np.abs(rev.angles_deg - a))) for a in (0, 90, 180, 270)}
    assert rev.distances_mm[nearest[0]] == pytest.approx(3500, abs=1)
    assert rev.distances_mm[nearest[90]] == pytest.approx(3000, abs=1)
    assert rev.distances_mm[nearest[180]] == pytest.approx(3500, abs=1)
    assert rev.distances_mm[nearest[270]] == pytest.approx(3000, abs=1)


def test_lidar_mount_offset_moves_the_origin() -> None:
    params = QUIET.model_copy(update={"lidar": QUIET.lidar.model_copy(update={"mount_x_m": 0.1})})
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=params)
    rev = world.lidar(0).revolution(0.0)
    expected = box_distance(-np.radians(rev.angles_deg), 0.1, 0.0, 3.5, 3.0)
    np.testing.assert_allclose(rev.distances_mm, expected * 1000.0, atol=1e-6)


def test_an_object_on_the_left_appears_near_270_degrees() -> None:
    post = Circle(type="circle", label="post", center=(0.0, 1.0), radius=0.05, solid=False)
    world = World(box_room(3.5, 3.0, post), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    near = rev.angles_deg[(rev.distances_mm > 0) & (rev.distances_mm < 1200)]
    assert len(near) >= 3
    assert np.all(np.abs(near - 270.0) < 4.0)
    # Turned to face the post, it is straight ahead.
    world = World(box_room(3.5, 3.0, post), poses=[Pose2D(0.0, 0.0, math.pi / 2)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    near = rev.angles_deg[(rev.distances_mm > 0) & (rev.distances_mm < 1200)]
    assert np.all((near < 4.0) | (near > 356.0))


def test_another_robot_is_a_few_points_and_a_robot_never_sees_itself() -> None:
    poses = [Pose2D(-0.5, 0.0, 0.0), Pose2D(0.5, 0.0, 0.3)]
    world = World(box_room(), poses=poses, params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    a = np.radians(rev.angles_deg)
    d = rev.distances_mm / 1000.0
    hits = np.stack([-0.5 + d * np.cos(-a), d * np.sin(-a)], axis=1)[d > 0]
    on_other = np.linalg.norm(hits - np.array([0.5, 0.0]), axis=1) < 0.2
    assert 2 <= on_other.sum() <= 10
    # Everything else is a wall: no return from the robot's own shafts or post.
    assert np.all(np.isclose(np.abs(hits[~on_other]), [3.5, 3.0], atol=1e-6).any(axis=1))
    alone = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    assert alone.lidar(0).revolution(0.0).distances_mm.min() > 2999


def test_range_limits_give_no_return() -> None:
    close = Circle(type="circle", label="close", center=(0.1, 0.0), radius=0.01, solid=False)
    world = World(box_room(3.5, 3.0, close), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    front = (rev.angles_deg < 5) | (rev.angles_deg > 355)
    assert np.any(rev.distances_mm[front] == 0)
    assert np.all(rev.quality[rev.distances_mm == 0] == 0)
    huge = World(box_room(20.0, 3.0), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    rev = huge.lidar(0).revolution(0.0)
    ahead = rev.distances_mm[(rev.angles_deg < 2) | (rev.angles_deg > 358)]
    assert np.all(ahead == 0)
    assert rev.distances_mm.max() <= 12000


def test_noise_and_dropouts_have_the_configured_size() -> None:
    params = WorldParams(lidar=LidarModel(sigma_m=0.003, sigma_rel=0.005, dropout=0.05))
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=params)
    errors, dropped, total = [], 0, 0
    for k in range(40):
        rev = world.lidar(0).revolution(k / 5.5)
        pose = world.pose(0)
        world_angle = pose.theta - np.radians(rev.angles_deg)
        expected = box_distance(world_angle, pose.x, pose.y, 3.5, 3.0)
        ok = rev.distances_mm > 0
        sigma = 0.003 + 0.005 * expected[ok]
        errors.append((rev.distances_mm[ok] / 1000.0 - expected[ok]) / sigma)
        dropped += int((~ok).sum())
        total += ok.size
    z = np.concatenate(errors)
    assert 0.9 < z.std() < 1.1
    assert abs(z.mean()) < 0.05
    assert 0.04 < dropped / total < 0.06


def test_scan_follows_the_robot_turning_during_the_revolution() -> None:
    world = World(box_room(), poses=[Pose2D(0.0, 0.0, 0.0)], params=QUIET)
    world.command(0, 0.0, -115.0, 115.0)  # 1 rad/s counter-clockwise
    t = 2.0023  # between two physics steps
    rev = world.lidar(0).revolution(t)
    # The true heading at each sample's time: the physics stepped through the revolution,
    # interpolated between its 5 ms steps.
    period = 1 / 5.5
    grid_t = 2.0 + np.arange(0, 40) * world.dt
    grid_th = []
    for tk in grid_t:
        world.step_to(tk)
        grid_th.append(world.pose(0).theta)
    sample_t = t + np.arange(360) * period / 360
    headings = np.interp(sample_t, grid_t, np.unwrap(grid_th))
    expected = box_distance(headings - np.radians(rev.angles_deg), 0.0, 0.0, 3.5, 3.0)
    np.testing.assert_allclose(rev.distances_mm, expected * 1000.0, atol=1.0)
    # Ignoring the rotation would be far off at the end of the revolution.
    static = box_distance(headings[0] - np.radians(rev.angles_deg), 0.0, 0.0, 3.5, 3.0)
    assert np.abs(rev.distances_mm - static * 1000.0).max() > 100.0


def drive_fleet(world: World, order: str) -> list[object]:
    """Query three robots' sources over 3 s, in one of two orders; return everything read."""
    out: list[object] = []
    for i in range(3):
        world.command(i, 0.0, 150.0, 180.0)
    for step in range(1, 31):
        t = step * 0.1
        robots = range(3) if order == "forward" else reversed(range(3))
        for i in robots:
            if order == "forward":
                out.append((i, world.base(i).feedback(t)))
                if step % 2 == 0:
                    rev = world.lidar(i).revolution(t)
                    out.append((i, rev.distances_mm.tolist(), rev.angles_deg.tolist()))
            else:
                if step % 2 == 0:
                    rev = world.lidar(i).revolution(t)
                    out.append((i, rev.distances_mm.tolist(), rev.angles_deg.tolist()))
                out.append((i, world.base(i).feedback(t)))
        if step == 15:
            world.command(1, t, -100.0, 100.0)
    return out


def test_world_is_deterministic_for_a_seed_whoever_asks_first() -> None:
    scene = load_scene("two_chairs_and_box")
    a = drive_fleet(World(scene, seed=3), "forward")
    b = drive_fleet(World(scene, seed=3), "backward")
    key = lambda item: (item[0], repr(item[1:]))  # noqa: E731
    assert sorted(a, key=key) == sorted(b, key=key)
    c = drive_fleet(World(scene, seed=4), "forward")
    assert sorted(c, key=key) != sorted(a, key=key)


def test_reads_from_threads_match_a_sequential_run() -> None:
    scene = load_scene("chair_and_box")

    def make() -> World:
        world = World(scene, seed=11)
        for i in range(3):
            world.command(i, 0.0, 160.0, 200.0)
        return world

    def read(world: World, i: int) -> list[object]:
        out: list[object] = []
        for step in range(1, 41):
            t = step * 0.05
            out.append(world.base(i).feedback(t))
            if step % 4 == 0:
                out.append(world.lidar(i).revolution(t).distances_mm.tolist())
        return out

    sequential = make()
    expected = [read(sequential, i) for i in range(3)]
    threaded = make()
    results: list[list[object]] = [[], [], []]

    def worker(i: int) -> None:
        results[i] = read(threaded, i)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert results == expected


def test_a_round_room_is_seen_at_its_radius_and_a_stadium_end_bends() -> None:
    wall = Arc(type="arc", label="wall", center=(0.0, 0.0), radius=2.5)
    room = Scene("round", "", None, (0.0, 0.0), 1.0, -90.0, (wall,))
    world = World(room, poses=[Pose2D(0.0, 0.0, 0.7)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    np.testing.assert_allclose(rev.distances_mm, 2500.0, atol=1e-6)
    # Off the middle, each ray ends on the circle: |p + d·u| = 2.5 m.
    world = World(room, poses=[Pose2D(1.0, 0.5, -0.3)], params=QUIET)
    rev = world.lidar(0).revolution(0.0)
    phi = -0.3 - np.radians(rev.angles_deg)
    ends = np.array([1.0, 0.5]) + (rev.distances_mm / 1000.0)[:, None] * np.column_stack(
        [np.cos(phi), np.sin(phi)]
    )
    np.testing.assert_allclose(np.hypot(ends[:, 0], ends[:, 1]), 2.5, atol=1e-6)
    scene = load_scene("stadium")
    world = World(scene, 6, params=QUIET)
    for i in range(6):
        rev = world.lidar(i).revolution(0.0)
        assert np.all(rev.distances_mm > 0)  # closed all round, nothing beyond 12 m
        assert rev.distances_mm.max() < 12000.0
