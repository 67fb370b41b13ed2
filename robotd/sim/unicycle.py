"""A noisy kinematic unicycle: the world behind the navigation tests and bench.

It implements :class:`~robotd.sim.sources.BaseSource` (wheel speeds in, encoder and gyro
feedback out), so the Kobuki emulator can drive it unchanged; the tests and the bench
without the emulator drive it directly with body velocities (:meth:`Unicycle.drive`).

Noise: each wheel's achieved speed is off by a random factor redrawn every
``slip_period_s`` (slip, uneven floor), and the pose the controller sees carries white
noise (:meth:`Unicycle.observed_pose`), standing in for SLAM's jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.drivers.kobuki.protocol import METRES_PER_TICK, WHEEL_BASE_M
from robotd.frames import Pose2D
from robotd.sim.sources import BaseFeedback


@dataclass(frozen=True, slots=True)
class UnicycleNoise:
    wheel_slip: float = 0.03
    """Standard deviation of each wheel's relative speed error."""
    slip_period_s: float = 0.5
    pose_xy: float = 0.005
    """Standard deviation of the observed position, metres."""
    pose_theta: float = 0.005
    """Standard deviation of the observed heading, radians."""

    @classmethod
    def none(cls) -> UnicycleNoise:
        return cls(0.0, 0.5, 0.0, 0.0)


class Unicycle:
    """The true pose of a differential-drive base in the map frame, integrated exactly."""

    def __init__(
        self, pose: Pose2D, noise: UnicycleNoise | None = None, seed: int = 0, t: float = 0.0
    ) -> None:
        self.pose = pose
        self.noise = noise or UnicycleNoise()
        self.rng = np.random.default_rng(seed)
        self.t = t
        self.left = 0.0
        self.right = 0.0
        self._gain = (1.0, 1.0)
        self._next_slip = t
        self._dist_l = 0.0
        self._dist_r = 0.0
        self.bumper = 0
        self.cliff = 0
        self.wheel_drop = 0

    # -- body-velocity interface (tests, bench without the emulator) ----------------------
    def drive(self, v: float, omega: float) -> None:
        """Set wheel speeds from body velocities (m/s, rad/s)."""
        self.left = v - omega * WHEEL_BASE_M / 2.0
        self.right = v + omega * WHEEL_BASE_M / 2.0

    def advance(self, t: float) -> None:
        """Integrate the motion up to time ``t`` (exact arcs between slip redraws)."""
        while self.t < t:
            if self.t >= self._next_slip:
                s = self.noise.wheel_slip
                self._gain = (
                    1.0 + s * float(self.rng.standard_normal()),
                    1.0 + s * float(self.rng.standard_normal()),
                )
                self._next_slip = self.t + self.noise.slip_period_s
            dt = min(t, self._next_slip) - self.t
            vl, vr = self.left * self._gain[0], self.right * self._gain[1]
            self._dist_l += vl * dt
            self._dist_r += vr * dt
            self.pose = self.pose @ arc_step((vl + vr) / 2.0, (vr - vl) / WHEEL_BASE_M, dt)
            self.t += dt

    def observed_pose(self) -> Pose2D:
        """The true pose plus the observation noise."""
        n = self.noise
        e = self.rng.standard_normal(3)
        return Pose2D(
            self.pose.x + n.pose_xy * float(e[0]),
            self.pose.y + n.pose_xy * float(e[1]),
            self.pose.theta + n.pose_theta * float(e[2]),
        )

    # -- BaseSource (the Kobuki emulator) ------------------------------------------------
    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self.advance(t)
        self.left, self.right = left_mm_s / 1000.0, right_mm_s / 1000.0

    def feedback(self, t: float) -> BaseFeedback:
        self.advance(t)
        return BaseFeedback(
            left_ticks=round(self._dist_l / METRES_PER_TICK),
            right_ticks=round(self._dist_r / METRES_PER_TICK),
            heading_rad=self.pose.theta,
            rate_rad_s=(self.right - self.left) / WHEEL_BASE_M,
            bumper=self.bumper,
            cliff=self.cliff,
            wheel_drop=self.wheel_drop,
        )


def arc_step(v: float, omega: float, dt: float) -> Pose2D:
    """The body-frame displacement of a unicycle at constant (v, ω) for dt: an exact arc
    (both unicycles, this noisy one and :class:`robotd.sim.scripted.UnicycleBase`)."""
    dth = omega * dt
    if abs(dth) < 1e-9:
        return Pose2D(v * dt, 0.0, 0.0)
    r = v / omega
    return Pose2D(r * math.sin(dth), r * (1.0 - math.cos(dth)), dth)
