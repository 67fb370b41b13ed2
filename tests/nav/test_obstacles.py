"""The map guard (Fig. 3.6) and the lidar guard (Fig. 3.7) on crafted maps and scans."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robotd.frames import Pose2D
from robotd.messages import OccupancyGrid, Scan
from robotd.nav import obstacles as O
from robotd.nav.config import GuardsConfig

G = GuardsConfig()
RES = 0.05
ORIGIN = Pose2D(-5.0, -5.0, 0.0)


def grid(data: np.ndarray, origin: Pose2D = ORIGIN, version: int = 1) -> OccupancyGrid:
    return OccupancyGrid(0.0, RES, origin, data.astype(np.int8), version)


def empty(n: int = 200) -> np.ndarray:
    return np.zeros((n, n), dtype=np.int8)


def wall_at_x(x: float, n: int = 200, thickness: int = 2) -> np.ndarray:
    """A wall across the map at map x (the grid's origin at (-5, -5))."""
    data = empty(n)
    col = int((x + 5.0) / RES)
    data[:, col : col + thickness] = 100
    return data


@settings(max_examples=30, deadline=None)
@given(
    mask=hnp.arrays(np.bool_, st.tuples(st.integers(1, 20), st.integers(1, 20))),
    size=st.integers(1, 4),
)
def test_erosion_kernel_matches_reference(mask: np.ndarray, size: int) -> None:
    assert np.array_equal(O.erode_square(mask, size), O.erode_square_reference(mask, size))


@settings(max_examples=30, deadline=None)
@given(
    mask=hnp.arrays(np.bool_, st.tuples(st.integers(1, 16), st.integers(1, 16))),
    radius=st.floats(0.0, 6.0),
)
def test_distance_kernel_matches_reference(mask: np.ndarray, radius: float) -> None:
    got = O.obstacle_distance(mask, radius)
    ref = O.obstacle_distance_reference(mask, radius)
    assert np.allclose(got, ref, atol=1e-5)


def test_pretreat_drops_specks_keeps_walls_and_inflates_by_radius_plus_margin() -> None:
    data = wall_at_x(1.0)
    data[20, 20] = 100  # a lone noisy cell
    data[30, 40] = 50  # below the occupancy threshold
    data[100:110, 10:12] = -1  # unknown: not an obstacle
    inflated = O.pretreat(grid(data), G)
    mask = inflated.inflated
    assert not mask[20, 20]
    assert not mask[30, 40]
    assert not mask[105, 11]
    col = int(6.0 / RES)
    radius_cells = (G.robot_radius + G.margin) / RES
    assert mask[100, col]
    assert mask[100, col - math.floor(radius_cells)]
    assert not mask[100, col - math.floor(radius_cells) - 2]


def test_map_guard_fires_heading_into_a_wall_and_not_along_or_away() -> None:
    inflated = O.pretreat(grid(wall_at_x(1.0)), G)
    edge = 1.0 - (G.robot_radius + G.margin)
    near = Pose2D(edge - 0.05, 0.0, 0.0)  # facing the wall, 5 cm from its inflated edge
    assert O.map_blocked(inflated, near, 1.0, G.lookahead)
    assert not O.map_blocked(inflated, near, -1.0, G.lookahead)  # reversing away
    assert not O.map_blocked(inflated, near, 0.0, G.lookahead)  # turning in place
    assert not O.map_blocked(inflated, Pose2D(edge - 0.5, 0.0, 0.0), 1.0, G.lookahead)
    along = Pose2D(edge - 0.05, 0.0, math.pi / 2)
    assert not O.map_blocked(inflated, along, 1.0, G.lookahead)
    facing_away = Pose2D(edge - 0.05, 0.0, math.pi)
    assert O.map_blocked(inflated, facing_away, -1.0, G.lookahead)  # backing into it


def test_map_guard_lets_a_robot_inside_the_zone_leave_but_not_go_deeper() -> None:
    inflated = O.pretreat(grid(wall_at_x(1.0)), G)
    inside = Pose2D(0.9, 0.0, 0.0)  # 10 cm from the wall: within the inflation
    assert O.map_blocked(inflated, inside, 1.0, G.lookahead)
    assert not O.map_blocked(inflated, inside, -1.0, G.lookahead)


def test_map_guard_is_quiet_on_a_clear_map_and_off_the_map() -> None:
    inflated = O.pretreat(grid(empty()), G)
    assert not inflated.inflated.any()
    assert not O.map_blocked(inflated, Pose2D(0.0, 0.0, 0.3), 1.0, G.lookahead)
    assert not O.map_blocked(inflated, Pose2D(50.0, 0.0, 0.3), 1.0, G.lookahead)


def test_map_guard_respects_the_map_origin_rotation() -> None:
    data = empty()
    data[:, 120:122] = 100  # a wall across the grid's x axis, 6 m from its origin
    rotated = Pose2D(0.0, 0.0, math.pi / 2)  # the grid's x axis is the map's +y
    inflated = O.pretreat(grid(data, origin=rotated), G)
    pose = Pose2D(-2.0, 5.75, math.pi / 2)  # map +y is grid +x; 0.25 m short of the wall
    assert O.map_blocked(inflated, pose, 1.0, G.lookahead)
    assert not O.map_blocked(inflated, Pose2D(-2.0, 4.0, math.pi / 2), 1.0, G.lookahead)


def make_scan(points: list[tuple[float, float]], n: int = 360, far: float = 3.0) -> Scan:
    """A scan seeing a far circular wall plus the given (angle, range) returns."""
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    ranges = np.full(n, far)
    for angle, rng in points:
        i = round((angle + math.pi) / (2 * math.pi) * n) % n
        ranges[i] = rng
    return Scan(
        0.0, angles, ranges, np.ones(n, dtype=bool), np.full(n, 40, np.uint8), 0.15, 12.0, 0.1
    )


def turtlebot_shafts(bearing: float, distance: float) -> list[tuple[float, float]]:
    """Four thin shafts of another Turtlebot (Fig. 3.7) centred at (bearing, distance)."""
    cx, cy = distance * math.cos(bearing), distance * math.sin(bearing)
    out = []
    for sx, sy in ((0.1, 0.1), (0.1, -0.1), (-0.1, 0.1), (-0.1, -0.1)):
        x, y = cx + sx, cy + sy
        out.append((math.atan2(y, x), math.hypot(x, y)))
    return out


def test_lidar_guard_fires_on_a_turtlebot_ahead() -> None:
    scan = make_scan(turtlebot_shafts(0.0, 0.35))
    assert O.lidar_blocked(scan, 1.0, G) >= G.sector_min_points
    # The same robot behind: only reversing is blocked.
    behind = make_scan(turtlebot_shafts(math.pi, 0.35))
    assert O.lidar_blocked(behind, 1.0, G) == 0
    assert O.lidar_blocked(behind, -1.0, G) >= G.sector_min_points


@pytest.mark.parametrize(
    "points",
    [
        [],  # clear
        turtlebot_shafts(0.0, 1.0),  # far ahead
        turtlebot_shafts(math.radians(90), 0.35),  # beside (outside the sector)
        [(0.0, 0.3), (0.05, 0.3)],  # two stray returns: under the threshold
    ],
)
def test_lidar_guard_stays_quiet(points: list[tuple[float, float]]) -> None:
    assert O.lidar_blocked(make_scan(points), 1.0, G) == 0


def test_lidar_guard_ignores_invalid_returns_and_pure_rotation() -> None:
    scan = make_scan(turtlebot_shafts(0.0, 0.3))
    invalid = Scan(
        0.0,
        scan.angles,
        scan.ranges,
        np.zeros(len(scan), dtype=bool),
        scan.quality,
        scan.range_min,
        scan.range_max,
        0.1,
    )
    assert O.lidar_blocked(invalid, 1.0, G) == 0
    assert O.lidar_blocked(scan, 0.0, G) == 0


def test_sector_wraps_around_pi() -> None:
    scan = make_scan([(math.pi - 0.01, 0.3), (-math.pi + 0.01, 0.3), (math.pi - 0.05, 0.3)])
    assert O.sector_count(scan, math.pi, math.radians(40), 0.45) == 3


def test_lidar_guard_fires_on_something_brushing_the_flank() -> None:
    """A robot parked beside the path shows close returns outside the narrow sector ahead:
    driving on would brush the base's side (the simulator's first collision, fixed)."""
    flank = [(math.radians(a), 0.26) for a in (60.0, 62.0, 64.0)]
    scan = make_scan(flank)
    assert O.sector_count(scan, 0.0, math.radians(G.sector_deg), G.sector_range) == 0
    assert O.lidar_blocked(scan, 1.0, G) == 3
    assert O.lidar_blocked(scan, -1.0, G) == 0  # backing away from it is fine


def test_the_side_of_an_obstacle_is_measured_across_the_circle_not_along_it() -> None:
    # A robot at (1.5, 0) on its circle; returns 0.5 m ahead on the tangent, then off it.
    ahead = np.array([[1.5, 0.5], [1.52, 0.45]])
    shift = np.array([0.25, 0.0])
    assert O.obstacle_side(ahead, 1.5, 0.0) == 0
    assert O.obstacle_side(ahead + shift, 1.5, 0.0) == 1  # outwards
    assert O.obstacle_side(ahead - shift, 1.5, 0.0) == -1  # towards the centre
    assert O.obstacle_side(np.zeros((0, 2)), 1.5, 0.0) == 0
