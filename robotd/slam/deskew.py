"""Motion compensation of a lidar revolution: every beam re-expressed at the scan's stamp.

An RPLidar revolution takes a sixth of a second and is stamped when its first sample (the
S flag, the lidar's 0° mark) arrived; the lidar turns clockwise, so a beam at lidar angle
a° was measured a/360 of a revolution later. Meanwhile the robot moves: at the
controller's 1.5 rad/s turn rate a revolution spans 15° of heading, and matched as if it
were taken at one instant, the scan's heading lands about half of that away from the
odometry at its stamp. In the simulator this alone made SLAM's heading error peak at 10°
at the turns. Each beam is therefore moved by the odometry's motion from the stamp to its
own time (linear in time between odometry samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.arrays import FloatArray


@dataclass(frozen=True, slots=True)
class LidarMount:
    """Where the lidar sits on the base (``devices.lidar``): its 0° mark's yaw and offset."""

    yaw_deg: float = 0.0
    x: float = 0.0
    y: float = 0.0


def beam_delays(
    angles: FloatArray, ranges: FloatArray, scan_time: float, mount: LidarMount
) -> FloatArray:
    """Seconds after the stamp at which each beam (base_link bearing and range) was
    measured: its clockwise lidar angle over 360°, times the revolution's duration."""
    px = ranges * np.cos(angles) - mount.x
    py = ranges * np.sin(angles) - mount.y
    lidar_deg = (mount.yaw_deg - np.degrees(np.arctan2(py, px))) % 360.0
    return np.asarray(lidar_deg / 360.0 * scan_time, dtype=np.float64)


def deskew(
    angles: FloatArray,
    ranges: FloatArray,
    delays: FloatArray,
    times: FloatArray,
    motion: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Beams (bearing, range from base_link) as seen from the pose at the stamp.

    ``motion`` [M, 3] is the base's pose at ``times`` (seconds after the stamp, increasing,
    starting at 0) relative to its pose at the stamp; each beam's own pose is interpolated
    at its delay. Beams of range 0 (no return) stay 0.
    """
    heading = np.unwrap(motion[:, 2])
    mx = np.interp(delays, times, motion[:, 0])
    my = np.interp(delays, times, motion[:, 1])
    mt = np.interp(delays, times, heading)
    phi = mt + angles
    px = mx + ranges * np.cos(phi)
    py = my + ranges * np.sin(phi)
    out_angles = np.where(ranges > 0.0, np.arctan2(py, px), angles)
    out_ranges = np.where(ranges > 0.0, np.hypot(px, py), 0.0)
    return np.asarray(out_angles, dtype=np.float64), np.asarray(out_ranges, dtype=np.float64)


def deskew_reference(
    angles: FloatArray,
    ranges: FloatArray,
    delays: FloatArray,
    times: FloatArray,
    motion: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Plain-Python :func:`deskew`, beam by beam."""
    out_a, out_r = [], []
    for a, r, d in zip(angles, ranges, delays, strict=True):
        if not r > 0.0:
            out_a.append(float(a))
            out_r.append(0.0)
            continue
        j = max(0, min(int(np.searchsorted(times, d, side="right")) - 1, len(times) - 2))
        f = min(max((d - times[j]) / (times[j + 1] - times[j]), 0.0), 1.0)
        dth = math.remainder(float(motion[j + 1, 2] - motion[j, 2]), 2.0 * math.pi)
        x = motion[j, 0] + f * (motion[j + 1, 0] - motion[j, 0])
        y = motion[j, 1] + f * (motion[j + 1, 1] - motion[j, 1])
        th = motion[j, 2] + f * dth
        px, py = x + r * math.cos(th + a), y + r * math.sin(th + a)
        out_a.append(math.atan2(py, px))
        out_r.append(math.hypot(px, py))
    return np.array(out_a), np.array(out_r)
