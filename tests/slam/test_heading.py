"""The gyro's heading where a scan does not constrain rotation (robotd/slam/heading.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.arrays import FloatArray
from robotd.slam.heading import pull_heading, scan_heading_constraint

BEAMS = np.linspace(-math.pi, math.pi, 360, endpoint=False)
LASER = np.array([0.05, 0.0, 0.0])


def scan_of_circle(robot: FloatArray, centre: tuple[float, float], radius: float) -> FloatArray:
    """Ranges from the laser of a robot at ``robot`` (x, y, θ) to a round wall."""
    c, s = math.cos(robot[2]), math.sin(robot[2])
    ox, oy = robot[0] + c * LASER[0], robot[1] + s * LASER[0]
    dx, dy = np.cos(BEAMS + robot[2]), np.sin(BEAMS + robot[2])
    fx, fy = ox - centre[0], oy - centre[1]
    b = dx * fx + dy * fy
    return np.asarray(-b + np.sqrt(b * b - (fx * fx + fy * fy - radius * radius)))


def scan_of_box(robot: FloatArray, half_w: float, half_h: float) -> FloatArray:
    """Ranges from the laser of a robot at ``robot`` (x, y, θ) to an axis-aligned box."""
    c, s = math.cos(robot[2]), math.sin(robot[2])
    ox, oy = robot[0] + c * LASER[0], robot[1] + s * LASER[0]
    dx, dy = np.cos(BEAMS + robot[2]), np.sin(BEAMS + robot[2])
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (half_w - ox) / dx, (-half_w - ox) / dx)
        ty = np.where(dy > 0, (half_h - oy) / dy, (-half_h - oy) / dy)
    return np.asarray(np.minimum(np.abs(tx), np.abs(ty)))


def constraint(ranges: FloatArray) -> tuple[float, FloatArray]:
    ca, sa = np.cos(BEAMS), np.sin(BEAMS)
    return scan_heading_constraint(LASER, ca, sa, ranges, ranges <= 5.0, 0.05)


def test_a_round_wall_holds_no_rotation_and_its_valley_turns_about_its_centre() -> None:
    robot = np.array([0.8, -0.4, 0.6])
    information, valley = constraint(scan_of_circle(robot, (0.0, 0.0), 3.0))
    box_information, _ = constraint(scan_of_box(robot, 2.0, 1.5))
    assert information < 1e-6 * box_information
    # Turning the robot by dθ and moving it by valley·dθ (its frame) is a turn about the
    # room's centre: the scan it sees is the same.
    turn = 0.05
    c, s = math.cos(robot[2]), math.sin(robot[2])
    moved = robot + np.array(
        [(c * valley[0] - s * valley[1]) * turn, (s * valley[0] + c * valley[1]) * turn, turn]
    )
    np.testing.assert_allclose(
        scan_of_circle(moved, (0.0, 0.0), 3.0), scan_of_circle(robot, (0.0, 0.0), 3.0), atol=4e-3
    )


def test_a_box_holds_rotation_to_a_fraction_of_a_degree() -> None:
    information, _ = constraint(scan_of_box(np.array([0.3, 0.2, 0.4]), 2.0, 1.5))
    assert math.degrees(1.0 / math.sqrt(information)) < 0.5


def test_a_scan_with_too_few_surfaces_says_nothing() -> None:
    ranges = np.zeros(len(BEAMS))
    ranges[:5] = 1.0
    information, valley = constraint(ranges)
    assert information == 0.0
    assert not valley.any()


@pytest.mark.parametrize(("information", "share"), [(0.0, 1.0), (1e4, 0.5), (1e12, 0.0)])
def test_the_pose_moves_towards_the_odometry_by_the_share_the_scan_leaves(
    information: float, share: float
) -> None:
    pose = np.array([1.0, 2.0, math.pi / 2])
    valley = np.array([0.5, -0.2])
    odom_sigma = 0.01  # prior 1e4 rad⁻²
    pull_heading(pose, math.pi / 2 + 0.1, odom_sigma, information, valley)
    turn = 0.1 * share
    # the valley is in the robot's frame, which is turned by 90°: (0.5, -0.2) -> (0.2, 0.5)
    np.testing.assert_allclose(pose, [1.0 + 0.2 * turn, 2.0 + 0.5 * turn, math.pi / 2 + turn])


def test_the_pull_goes_the_short_way_round() -> None:
    pose = np.array([0.0, 0.0, math.pi - 0.01])
    pull_heading(pose, -math.pi + 0.01, 0.01, 0.0, np.zeros(2))
    assert pose[2] == pytest.approx(-math.pi + 0.01)
