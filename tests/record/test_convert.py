"""Bus messages to Foxglove messages.

The SDK's message objects expose no getters, but protobuf writes strings and packed arrays
verbatim, so the checks look for the expected bytes inside ``encode()``.
"""

from __future__ import annotations

import math
import re

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from robotd import messages as m
from robotd.frames import FrameTree, Pose2D
from robotd.record import convert


@given(st.floats(-math.pi, math.pi))
def test_quaternion_is_a_yaw_rotation(theta: float) -> None:
    q = convert.quaternion_yaw(theta)
    fields = dict(re.findall(r"(\w)=([-\d.e]+)", repr(q)))
    z, w = float(fields["z"]), float(fields["w"])
    assert float(fields["x"]) == 0.0
    assert float(fields["y"]) == 0.0
    # the x axis rotated by q: (1 - 2z², 2wz) = (cos θ, sin θ)
    assert math.isclose(1 - 2 * z * z, math.cos(theta), abs_tol=1e-12)
    assert math.isclose(2 * w * z, math.sin(theta), abs_tol=1e-12)


@given(st.lists(st.integers(-1, 100), min_size=1, max_size=200))
def test_shade_follows_map_server_grey_levels(values: list[int]) -> None:
    data = np.array(values, dtype=np.int8)
    grey = convert.shade(data)
    assert grey.dtype == np.uint8
    assert np.all(grey[data < 0] == convert.SHADE_UNKNOWN)
    assert np.all(grey[data == 0] == convert.SHADE_FREE)
    assert np.all(grey[data == 100] == convert.SHADE_OCCUPIED)
    known = data >= 0
    order = np.argsort(data[known], kind="stable")
    assert np.all(np.diff(grey[known][order].astype(int)) <= 0)  # more occupied, darker


def test_grid_keeps_ros_cells_and_adds_a_shade() -> None:
    data = np.array([[-1, 0, 50], [100, 7, -1]], dtype=np.int8)
    g = m.OccupancyGrid(10.0, 0.05, Pose2D(-1.0, -2.0, 0.0), data, 4)
    cells = np.empty((2, 3, 2), dtype=np.uint8)
    cells[..., 0] = convert.shade(data)
    cells[..., 1] = data.view(np.uint8)
    encoded = convert.grid(g, 0.0).encode()
    assert cells.tobytes() in encoded
    assert b"occupancy" in encoded
    assert b"shade" in encoded
    assert b"map" in encoded


def test_laser_scan_hides_invalid_samples() -> None:
    n = 8
    ranges = np.linspace(0.5, 4.0, n)
    valid = np.array([True, False] * (n // 2))
    scan = m.Scan(
        1.0,
        np.linspace(0, 2 * math.pi, n, endpoint=False),
        ranges,
        valid,
        np.full(n, 47, np.uint8),
        0.15,
        12.0,
        0.18,
    )
    encoded = convert.laser_scan(scan, 1e9).encode()
    shown = np.where(valid, ranges, np.nan)
    assert shown.tobytes() in encoded
    assert np.full(n, 47.0).tobytes() in encoded
    assert b"base_link" in encoded


def test_frame_transforms_carry_every_edge() -> None:
    tree = FrameTree().with_edge("map", "center", Pose2D(1.0, 2.0, 0.0))
    tree = tree.with_edge("center", "center/nevers", Pose2D(0.0, 0.0, 1.0))
    encoded = convert.frame_transforms(m.Frames(3.0, tree), 0.0).encode()
    for name in (b"map", b"center", b"center/nevers"):
        assert name in encoded


def test_peer_map_is_placed_in_the_peer_centre_frame() -> None:
    grid = m.OccupancyGrid(1.0, 0.1, Pose2D(-5.0, -5.0, 0.0), np.zeros((4, 4), np.int8))
    state = m.PeerState("nevers", 2.0, 1, (1.0, 2.0), Pose2D(0.5, 0.0, 0.0), None, grid)
    shift = convert.peer_center_shift(state)
    assert (shift @ grid.origin).is_close(Pose2D(-6.0, -7.0, 0.0))
    g = convert.peer_grid(state, 0.0)
    assert g is not None
    assert b"center/nevers" in g.encode()
    p = convert.peer_pose(state, 0.0)
    assert p is not None
    assert convert.peer_grid(m.PeerState("x", 1.0, 1, None, None, None, None), 0.0) is None
    summary = convert.peer_summary(state)
    assert summary["map"] == {"version": 0, "width": 4, "height": 4, "resolution": 0.1}


def test_log_message_keeps_event_and_fields() -> None:
    log = convert.log_message(
        {"event": "lidar lost", "level": "warning", "plugin": "rplidar", "port": "/dev/x"},
        "warning",
        1e9,
    )
    encoded = log.encode()
    assert b"lidar lost port=/dev/x" in encoded
    assert b"rplidar" in encoded
