"""Scripted sources for the device emulators: a rectangular room for the lidar and an ideal
unicycle for the base. Tests know the ground truth of both exactly."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from robotd.arrays import FloatArray
from robotd.drivers.kobuki.protocol import METRES_PER_TICK, WHEEL_BASE_M
from robotd.frames import Pose2D
from robotd.sim.sources import BaseFeedback, LidarRevolution
from robotd.sim.unicycle import arc_step


@dataclass
class RoomLidar:
    """A lidar standing still in an empty ``width`` × ``height`` room (metres).

    The lidar sits at (x, y) with its 0° mark pointing ``yaw`` (radians, counter-clockwise)
    in room coordinates. Every ``invalid_every``-th sample has no return (distance 0), and
    so does anything beyond ``range_max_m``.
    """

    width: float = 5.0
    height: float = 4.0
    x: float = 2.0
    y: float = 1.5
    yaw: float = 0.0
    scan_rate_hz: float = 5.5
    samples: int = 360
    invalid_every: int = 40
    range_max_m: float = 12.0
    quality: int = 47
    revolutions: int = 0

    def ray_distance(self, phi: npt.ArrayLike) -> FloatArray:
        """Distance (m) from the lidar to the wall along room-frame directions ``phi``."""
        p = np.asarray(phi, dtype=np.float64)
        c, s = np.cos(p), np.sin(p)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 1e-12, (self.width - self.x) / c, np.inf)
            tx = np.where(c < -1e-12, -self.x / c, tx)
            ty = np.where(s > 1e-12, (self.height - self.y) / s, np.inf)
            ty = np.where(s < -1e-12, -self.y / s, ty)
        return np.asarray(np.minimum(tx, ty), dtype=np.float64)

    def revolution(self, t: float) -> LidarRevolution:
        angles_deg = np.arange(self.samples, dtype=np.float64) * (360.0 / self.samples)
        phi = self.yaw - np.deg2rad(angles_deg)  # clockwise lidar angles
        dist_m = self.ray_distance(phi)
        dist_mm = np.where(dist_m <= self.range_max_m, dist_m * 1000.0, 0.0)
        if self.invalid_every > 0:
            dist_mm[:: self.invalid_every] = 0.0
        self.revolutions += 1
        return LidarRevolution(
            angles_deg, dist_mm, np.full(self.samples, self.quality, dtype=np.uint8)
        )


@dataclass
class UnicycleBase:
    """An ideal differential drive: wheels follow the commanded speeds instantly, encoders
    count exact ticks, the gyro reports the true heading. Bumpers etc. are set by tests."""

    wheel_base_m: float = WHEEL_BASE_M
    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    bumper: int = 0
    cliff: int = 0
    wheel_drop: int = 0
    left_m: float = 0.0
    right_m: float = 0.0
    left_m_s: float = 0.0
    right_m_s: float = 0.0
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    """(t, left mm/s, right mm/s) of every command received."""
    _t: float | None = None

    def _advance(self, t: float) -> None:
        if self._t is None:
            self._t = t
            return
        dt = max(0.0, t - self._t)
        self._t = t
        v = 0.5 * (self.left_m_s + self.right_m_s)
        omega = (self.right_m_s - self.left_m_s) / self.wheel_base_m
        # Exact arcs, so the truth does not depend on the call rate.
        pose = Pose2D(self.x, self.y, self.heading) @ arc_step(v, omega, dt)
        self.x, self.y, self.heading = pose.x, pose.y, pose.theta
        self.left_m += self.left_m_s * dt
        self.right_m += self.right_m_s * dt

    @property
    def rate(self) -> float:
        return (self.right_m_s - self.left_m_s) / self.wheel_base_m

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self._advance(t)
        self.left_m_s, self.right_m_s = left_mm_s / 1000.0, right_mm_s / 1000.0
        self.commands.append((t, left_mm_s, right_mm_s))

    def feedback(self, t: float) -> BaseFeedback:
        self._advance(t)
        return BaseFeedback(
            left_ticks=round(self.left_m / METRES_PER_TICK),
            right_ticks=round(self.right_m / METRES_PER_TICK),
            heading_rad=self.heading,
            rate_rad_s=self.rate,
            bumper=self.bumper,
            cliff=self.cliff,
            wheel_drop=self.wheel_drop,
        )
