"""Motion of the Kobuki base, pure: dead reckoning from encoders and gyro (§2.8)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from robotd.drivers.kobuki.protocol import (
    TICK_TO_RAD,
    WHEEL_BASE_M,
    WHEEL_RADIUS_M,
    CoreSensors,
    Inertia,
)
from robotd.frames import Pose2D, wrap_angle


@dataclass
class DiffDriveOdometry:
    """kobuki_core's dead reckoning (§2.8): wheel increments from 16-bit encoder deltas,
    an Euler step with the heading before the step, and (kobuki_node's default) the
    heading replaced by the gyro's, zeroed at its first reading."""

    wheel_base_m: float = WHEEL_BASE_M
    wheel_radius_m: float = WHEEL_RADIUS_M
    use_gyro_heading: bool = True
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    _last: tuple[int, int, int] | None = None
    _gyro_offset: float | None = None

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    def rebase(self) -> None:
        """Forget the encoder and gyro baselines (after a reconnect: the base may have
        rebooted); the pose carries on from where it was."""
        self._last = None
        self._gyro_offset = None

    def update(self, core: CoreSensors, inertia: Inertia | None) -> bool:
        """Advance by one feedback packet; False for the first packet (baseline only)."""
        gyro = None
        if self.use_gyro_heading and inertia is not None:
            if self._gyro_offset is None:
                self._gyro_offset = inertia.angle_rad - self.theta
            gyro = wrap_angle(inertia.angle_rad - self._gyro_offset)
        last = self._last
        self._last = (core.left_encoder, core.right_encoder, core.timestamp_ms)
        if last is None:
            return False
        d_left = _delta16(core.left_encoder, last[0]) * TICK_TO_RAD
        d_right = _delta16(core.right_encoder, last[1]) * TICK_TO_RAD
        dt = _delta16(core.timestamp_ms, last[2]) / 1000.0
        ds = self.wheel_radius_m * (d_left + d_right) / 2.0
        d_theta = self.wheel_radius_m * (d_right - d_left) / self.wheel_base_m
        self.x += ds * math.cos(self.theta)
        self.y += ds * math.sin(self.theta)
        if gyro is not None:
            assert inertia is not None
            self.theta = gyro
            omega = inertia.rate_rad_s
        else:
            self.theta = wrap_angle(self.theta + d_theta)
            omega = d_theta / dt if dt > 0 else self.omega
        if dt > 0:
            self.v = ds / dt
            self.omega = omega
        return True


def _delta16(now: int, last: int) -> int:
    """Signed difference of two u16 counters (the wrap at 65536)."""
    d = (now - last) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d
