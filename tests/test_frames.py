"""Pose2D group laws, the frame tree and the report's (d, θ) sign rule (§3.2, Fig. 3.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robotd.frames import (
    FrameError,
    FrameTree,
    Pose2D,
    circle_coordinates,
    circle_point,
    depart_pose,
    wrap_angle,
)

coord = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
poses = st.builds(Pose2D, coord, coord, angle)
radii = st.floats(0.2, 10.0)


def close(a: Pose2D, b: Pose2D, tol: float = 1e-7) -> bool:
    return a.is_close(b, tol)


@given(poses, poses, poses)
def test_composition_is_associative(a: Pose2D, b: Pose2D, c: Pose2D) -> None:
    assert close((a @ b) @ c, a @ (b @ c), 1e-6)


@given(poses)
def test_identity_and_inverse(a: Pose2D) -> None:
    e = Pose2D.identity()
    assert close(a @ e, a)
    assert close(e @ a, a)
    assert close(a @ a.inverse(), e)
    assert close(a.inverse() @ a, e)
    assert close(a.inverse().inverse(), a)


@given(poses, poses)
def test_inverse_of_product(a: Pose2D, b: Pose2D) -> None:
    assert close((a @ b).inverse(), b.inverse() @ a.inverse(), 1e-6)


@given(poses, poses, st.lists(st.tuples(coord, coord), min_size=1, max_size=10))
def test_apply_matches_composition(a: Pose2D, b: Pose2D, pts: list[tuple[float, float]]) -> None:
    p = np.array(pts)
    np.testing.assert_allclose(a.apply(b.apply(p)), (a @ b).apply(p), atol=1e-6)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-6)


@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_range(x: float) -> None:
    w = wrap_angle(x)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(x), abs_tol=1e-6)
    assert math.isclose(math.sin(w), math.sin(x), abs_tol=1e-6)


def test_tree_lookup_between_branches() -> None:
    tree = (
        FrameTree()
        .with_edge("map", "center", Pose2D(2.0, 1.0, 0.0))
        .with_edge("center", "depart", Pose2D(-1.5, 0.0, 0.0))
        .with_edge("map", "base_link", Pose2D(0.5, 1.0, math.pi / 2))
    )
    t = tree.lookup("center", "base_link")
    assert close(t, Pose2D(-1.5, 0.0, math.pi / 2))
    assert close(tree.lookup("depart", "center"), Pose2D(1.5, 0.0, 0.0))
    assert close(tree.lookup("base_link", "base_link"), Pose2D())


@given(poses, poses, poses)
def test_tree_lookup_is_consistent(a: Pose2D, b: Pose2D, c: Pose2D) -> None:
    tree = FrameTree().with_edge("map", "a", a).with_edge("a", "b", b).with_edge("map", "c", c)
    assert close(tree.lookup("c", "b"), c.inverse() @ a @ b, 1e-6)
    assert close(tree.lookup("b", "c"), tree.lookup("c", "b").inverse(), 1e-6)


def test_tree_refuses_cycles_unknown_and_disconnected_frames() -> None:
    tree = FrameTree().with_edge("map", "a", Pose2D()).with_edge("a", "b", Pose2D())
    with pytest.raises(FrameError):
        tree.with_edge("b", "a", Pose2D())
    with pytest.raises(FrameError):
        tree.with_edge("a", "map", Pose2D())
    with pytest.raises(FrameError):
        tree.lookup("map", "nowhere")
    island = FrameTree({"x": ("y", Pose2D())})
    with pytest.raises(FrameError):
        island.lookup("map", "x")


def test_tree_is_immutable_snapshot() -> None:
    tree = FrameTree().with_edge("map", "a", Pose2D(1.0, 0.0, 0.0))
    newer = tree.with_edge("map", "a", Pose2D(2.0, 0.0, 0.0))
    assert tree.lookup("map", "a").x == 1.0
    assert newer.lookup("map", "a").x == 2.0


def test_sign_rule_robot_right_of_depart_is_positive() -> None:
    # Depart on the circle at (-R, 0), x axis towards the centre: its right is -y.
    depart = depart_pose(Pose2D(-1.5, 0.0, 0.0))
    assert math.isclose(depart.theta, 0.0, abs_tol=1e-12)
    right = Pose2D(-1.5 * math.cos(0.3), -1.5 * math.sin(0.3), 0.0)
    left = Pose2D(-1.5 * math.cos(0.3), 1.5 * math.sin(0.3), 0.0)
    d, theta = circle_coordinates(right, depart)
    assert math.isclose(d, 1.5)
    assert math.isclose(theta, 0.3)
    assert depart.inverse().apply([right.x, right.y])[1] < 0  # right of depart = negative y
    assert math.isclose(circle_coordinates(left, depart)[1], -0.3)


@given(radii, st.floats(-math.pi, math.pi), st.floats(-3.0, 3.0), radii)
def test_sign_rule_matches_depart_frame_y(r0: float, phi0: float, dtheta: float, r: float) -> None:
    depart = depart_pose(Pose2D(r0 * math.cos(phi0), r0 * math.sin(phi0), 0.0))
    robot = Pose2D(*circle_point(r, dtheta, depart), 0.0)
    d, theta = circle_coordinates(robot, depart)
    assert math.isclose(d, r, rel_tol=1e-9)
    assert math.isclose(wrap_angle(theta - dtheta), 0.0, abs_tol=1e-9)
    y_in_depart = depart.inverse().apply([robot.x, robot.y])[1]
    if abs(y_in_depart) > 1e-6:
        assert math.copysign(1.0, theta) == -math.copysign(1.0, y_in_depart)


@given(radii, st.floats(-math.pi, math.pi))
def test_counter_clockwise_motion_increases_theta(r: float, phi: float) -> None:
    depart = depart_pose(Pose2D(r * math.cos(phi), r * math.sin(phi), 0.0))
    step = Pose2D(r * math.cos(phi + 0.1), r * math.sin(phi + 0.1), 0.0)
    assert math.isclose(circle_coordinates(step, depart)[1], 0.1, abs_tol=1e-9)
