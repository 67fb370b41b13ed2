"""The ``devices.base`` section: the Kobuki's port, limits and acceleration ramps."""

from __future__ import annotations

import math

from pydantic import Field

from robotd.section import Section


class BaseConfig(Section):
    port: str = "/dev/kobuki"
    baud: int = Field(115200, gt=0)
    deadman_s: float = Field(0.6, gt=0.0)
    """Stop the base when no fresh velocity command arrived for this long."""
    link_timeout_s: float = Field(0.1, gt=0.0)
    """Not alive (send nothing) after this long without a valid packet, as kobuki_core."""
    reopen_after_s: float = Field(1.0, gt=0.0)
    """Close and reopen the port after this long without a valid packet."""
    max_v: float = Field(0.7, gt=0.0)
    max_omega: float = Field(math.pi, gt=0.0)
    use_gyro_heading: bool = True
    gyro_calibration_s: float = Field(10.0, ge=0.0, le=300.0)
    """Seconds the wheels must have stood, with the gyro's bias measured, before a mission
    departs (robotd/drivers/kobuki/gyro.py); 0: depart at once. Only with the gyro's
    heading. The base also learns from every later stand."""
    reconnect_max_s: float = Field(5.0, gt=0.0)
    limit_acceleration: bool = True
    """Ramp velocity commands like kobuki_core's limiter; a full stop and the safety layer's
    commands are never ramped."""
    linear_accel: float = Field(0.5, gt=0.0)
    """m/s² while |v| grows (kobuki_core's AccelerationLimiter defaults, here and below)."""
    linear_decel: float = Field(0.6, gt=0.0)
    """m/s² while |v| shrinks."""
    angular_accel: float = Field(3.5, gt=0.0)
    """rad/s² while |ω| grows."""
    angular_decel: float = Field(4.2, gt=0.0)
    """rad/s² while |ω| shrinks."""
