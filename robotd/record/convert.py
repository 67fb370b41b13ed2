"""Bus messages as Foxglove messages, so that Foxglove or Lichtblick show a run as RViz would.

Pure functions: a message and a clock offset in, a ``foxglove.messages`` object out. Robot
stamps are ``time.monotonic()`` seconds; Foxglove wants epoch times, so every stamp is
shifted by one offset fixed when recording starts (``epoch = stamp + offset``), which keeps
the scan, pose and transform times consistent with each other.

What a Foxglove schema cannot hold exactly (a scan's per-sample angles, the valid mask,
velocities) goes to the exact ``/robotd/<topic>`` JSON channels (:mod:`robotd.record.codec`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from foxglove.messages import (
    FrameTransform,
    FrameTransforms,
    Grid,
    LaserScan,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Pose,
    PoseInFrame,
    Quaternion,
    Timestamp,
    Vector2,
    Vector3,
)
from foxglove.messages import Odometry as FoxOdometry

from robotd.arrays import Int8Array, UInt8Array
from robotd.frames import BASE_LINK, CENTER, MAP, Pose2D, peer_frame
from robotd.messages import (
    Frames,
    OccupancyGrid,
    Odometry,
    PeerState,
    PoseStamped,
    Scan,
)
from robotd.record.codec import to_jsonable

# map_server's grey levels: what a PGM of the map shows, so the Grid looks the same.
SHADE_FREE = 254
SHADE_OCCUPIED = 0
SHADE_UNKNOWN = 205

LOG_LEVELS = {
    "debug": LogLevel.Debug,
    "info": LogLevel.Info,
    "warning": LogLevel.Warning,
    "warn": LogLevel.Warning,
    "error": LogLevel.Error,
    "exception": LogLevel.Error,
    "critical": LogLevel.Fatal,
    "fatal": LogLevel.Fatal,
}


def epoch_offset() -> float:
    """Seconds to add to a monotonic stamp to get an epoch time (now's offset)."""
    return time.time() - time.monotonic()


def timestamp(stamp: float, offset: float) -> Timestamp:
    return Timestamp.from_epoch_secs(max(0.0, stamp + offset))


def quaternion_yaw(theta: float) -> Quaternion:
    """A rotation of ``theta`` about +z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def pose(p: Pose2D) -> Pose:
    return Pose(position=Vector3(x=p.x, y=p.y, z=0.0), orientation=quaternion_yaw(p.theta))


def transform(parent: str, child: str, p: Pose2D, ts: Timestamp) -> FrameTransform:
    """``p`` is T_parent_child (the child's pose in the parent), as FrameTransform wants."""
    return FrameTransform(
        timestamp=ts,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=p.x, y=p.y, z=0.0),
        rotation=quaternion_yaw(p.theta),
    )


def laser_scan(scan: Scan, offset: float, frame: str = BASE_LINK) -> LaserScan:
    """A LaserScan for display: invalid samples become NaN (not drawn), quality the intensity.

    Foxglove spreads the ranges evenly from start_angle to end_angle; the RPLidar's samples
    are nearly even, so the picture is right to a fraction of a degree. The exact angles are
    in the ``/robotd/scan`` channel.
    """
    ranges = np.where(scan.valid, scan.ranges, np.nan)
    n = len(scan)
    return LaserScan(
        timestamp=timestamp(scan.stamp, offset),
        frame_id=frame,
        pose=pose(Pose2D()),
        start_angle=float(scan.angles[0]) if n else 0.0,
        end_angle=float(scan.angles[-1]) if n else 0.0,
        ranges=ranges.tolist(),
        intensities=scan.quality.astype(np.float64).tolist(),
    )


def odometry(odom: Odometry, offset: float, prefix: str = "") -> FoxOdometry:
    return FoxOdometry(
        timestamp=timestamp(odom.stamp, offset),
        frame_id=prefix + "odom",
        body_frame_id=prefix + BASE_LINK,
        pose=pose(odom.pose),
        linear_velocity=Vector3(x=odom.v, y=0.0, z=0.0),
        angular_velocity=Vector3(x=0.0, y=0.0, z=odom.omega),
    )


def pose_in_frame(p: PoseStamped, offset: float, prefix: str = "") -> PoseInFrame:
    """``prefix`` goes in front of frame names (the station shows robots as ``lyon/map``)."""
    return PoseInFrame(
        timestamp=timestamp(p.stamp, offset), frame_id=prefix + p.frame, pose=pose(p.pose)
    )


def pose_transform(p: PoseStamped, offset: float, prefix: str = "") -> FrameTransforms:
    return FrameTransforms(
        transforms=[
            transform(prefix + p.frame, prefix + p.child, p.pose, timestamp(p.stamp, offset))
        ]
    )


def frame_transforms(frames: Frames, offset: float, prefix: str = "") -> FrameTransforms:
    """Every edge of the robot's frame tree (Fig. 3.10), parent -> child."""
    ts = timestamp(frames.stamp, offset)
    return FrameTransforms(
        transforms=[
            transform(prefix + parent, prefix + child, edge, ts)
            for child, (parent, edge) in frames.tree.edges.items()
        ]
    )


def shade(data: Int8Array) -> UInt8Array:
    """ROS occupancy (-1 unknown, 0..100) to map_server grey (254 free .. 0 occupied, 205)."""
    occ = data.astype(np.int16)
    grey = np.round(SHADE_FREE - occ.clip(0, 100) * (SHADE_FREE / 100.0)).astype(np.uint8)
    return np.where(occ < 0, np.uint8(SHADE_UNKNOWN), grey).astype(np.uint8)


# ``shade`` first: viewers colour a grid by its first field unless told otherwise.
GRID_FIELDS = [
    PackedElementField(name="shade", offset=0, type=PackedElementFieldNumericType.Uint8),
    PackedElementField(name="occupancy", offset=1, type=PackedElementFieldNumericType.Int8),
]


def grid(g: OccupancyGrid, offset: float, frame: str = MAP, shift: Pose2D | None = None) -> Grid:
    """The map as a Foxglove Grid with two fields per cell: ``shade`` (uint8 map_server
    grey; colour it with a gradient 0 -> 255, black to white) and ``occupancy`` (int8, the
    ROS values unchanged). ``shift`` places the grid's frame in ``frame`` (peers' maps)."""
    origin = g.origin if shift is None else shift @ g.origin
    cells = np.empty((g.height, g.width, 2), dtype=np.uint8)
    cells[..., 0] = shade(g.data)
    cells[..., 1] = g.data.view(np.uint8)
    return Grid(
        timestamp=timestamp(g.stamp, offset),
        frame_id=frame,
        pose=pose(origin),
        column_count=g.width,
        cell_size=Vector2(x=g.resolution, y=g.resolution),
        row_stride=2 * g.width,
        cell_stride=2,
        fields=GRID_FIELDS,
        data=cells.tobytes(),
    )


def peer_center_shift(state: PeerState) -> Pose2D:
    """T_center/peer_map/peer: the peer's centre frame has its map's rotation (§3.2)."""
    cx, cy = state.center if state.center is not None else (0.0, 0.0)
    return Pose2D(-cx, -cy, 0.0)


def peer_pose(state: PeerState, offset: float) -> PoseInFrame | None:
    """The peer's pose in its centre frame, drawn where FRAMES puts ``center/<peer>``."""
    if state.pose is None:
        return None
    return PoseInFrame(
        timestamp=timestamp(state.received, offset),
        frame_id=peer_frame(CENTER, state.name),
        pose=pose(state.pose),
    )


def peer_grid(state: PeerState, offset: float) -> Grid | None:
    if state.map is None or state.center is None:
        return None
    return grid(state.map, offset, peer_frame(CENTER, state.name), peer_center_shift(state))


def peer_summary(state: PeerState) -> dict[str, Any]:
    """What a peer told us, without its map cells (those go to ``/peers/<name>/map``)."""
    m = state.map
    map_info: dict[str, float] | None = None
    if m is not None:
        map_info = {"version": m.version, "width": m.width, "height": m.height}
        map_info["resolution"] = m.resolution
    return {
        "name": state.name,
        "received": state.received,
        "seq": state.seq,
        "connected": state.connected,
        "center": to_jsonable(state.center),
        "pose": to_jsonable(state.pose),
        "depart": to_jsonable(state.depart),
        "map": map_info,
    }


_LOG_SKIP = frozenset({"event", "level", "timestamp", "logger", "plugin", "exception"})


def log_message(event: Mapping[str, Any], method: str, epoch: float) -> Log:
    """A structlog event as a Foxglove Log: ``event k=v ...``, the plugin as its name."""
    level = str(event.get("level", method)).lower()
    parts = [str(event.get("event", ""))]
    parts += [f"{k}={v}" for k, v in event.items() if k not in _LOG_SKIP]
    text = " ".join(p for p in parts if p)
    if event.get("exception"):
        text += "\n" + str(event["exception"])
    return Log(
        timestamp=Timestamp.from_epoch_secs(epoch),
        level=LOG_LEVELS.get(level, LogLevel.Unknown),
        message=text,
        name=str(event.get("plugin", event.get("logger", "robotd"))),
    )
