"""Motion compensation of a revolution (robotd.slam.deskew)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.slam.deskew import LidarMount, beam_delays, deskew, deskew_reference
from tests.slam.support_world import cast, compose, scan_angles

ANGLES = scan_angles(360)
SCAN_TIME = 1.0 / 5.5


def test_beam_delays_follow_the_clockwise_sweep_from_the_zero_mark() -> None:
    angles = np.radians([0.0, -90.0, 180.0, 90.0, 1.0])  # base_link, counter-clockwise
    delays = beam_delays(angles, np.ones(5), 0.2, LidarMount())
    np.testing.assert_allclose(delays, [0.0, 0.05, 0.1, 0.15, 0.2 * 359 / 360], atol=1e-12)
    # a lidar mounted turned by 90°: its zero mark looks left
    turned = beam_delays(angles, np.ones(5), 0.2, LidarMount(yaw_deg=90.0))
    np.testing.assert_allclose(turned[[3, 0]], [0.0, 0.05], atol=1e-12)


def _revolution(start: np.ndarray, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ranges of a revolution taken while the robot moves at body twist ``motion`` (per
    second), each beam at its own time and pose, as the lidar sees them."""
    delays = beam_delays(ANGLES, np.ones_like(ANGLES), SCAN_TIME, LidarMount())
    ranges = np.empty_like(ANGLES)
    for k, (a, d) in enumerate(zip(ANGLES, delays, strict=True)):
        ranges[k] = cast(compose(start, motion * d), np.array([a]))[0]
    return ranges, delays


def test_a_turning_robot_sees_the_room_as_at_the_stamp() -> None:
    start = np.array([3.0, 2.0, 0.4])
    twist = np.array([0.15, 0.0, 1.5])  # the controller's speed and turn rate
    ranges, _ = _revolution(start, twist)
    times = np.linspace(0.0, SCAN_TIME, 9)
    motion = np.outer(times, twist)  # the pose at t relative to the stamp, as in _revolution
    delays = beam_delays(ANGLES, ranges, SCAN_TIME, LidarMount())
    angles, fixed = deskew(ANGLES, ranges, delays, times, motion)
    # every corrected beam ends on a wall as seen from the pose at the stamp
    seen = cast(start, angles)
    raw = cast(start, ANGLES)
    assert np.median(np.abs(fixed - seen)) < 1e-6
    assert np.median(np.abs(ranges - raw)) > 0.1  # uncorrected, it is off by decimetres


@settings(max_examples=30, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.1, 0.1), st.floats(-2.0, 2.0), st.floats(0.0, 0.05))
def test_deskew_matches_reference(vx: float, vy: float, omega: float, lag: float) -> None:
    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.2, 6.0, ANGLES.shape)
    ranges[::17] = 0.0  # no return: stays 0
    times = np.linspace(-lag, SCAN_TIME - lag, 9)
    motion = np.array([[vx * t, vy * t, omega * t + 0.01 * math.sin(7 * t)] for t in times])
    delays = beam_delays(ANGLES, ranges, SCAN_TIME, LidarMount(10.0, 0.05, -0.02)) - lag
    a, r = deskew(ANGLES, ranges, delays, times, motion)
    ra, rr = deskew_reference(ANGLES, ranges, delays, times, motion)
    np.testing.assert_allclose(r, rr, atol=1e-9)
    valid = ranges > 0
    np.testing.assert_allclose(np.cos(a[valid] - ra[valid]), 1.0, atol=1e-12)
    assert np.all(r[~valid] == 0.0)
