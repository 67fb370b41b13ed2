"""The ``devices.lidar`` section: the RPLidar's port, mount and timeouts."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from robotd.section import Section


class LidarConfig(Section):
    port: str = "/dev/rplidar"
    baud: int = Field(115200, gt=0)
    model: Literal["A1", "A2", "A3"] = "A1"
    mount_x: float = 0.0
    """Lidar position on the base, metres forward of base_link."""
    mount_y: float = 0.0
    mount_yaw_deg: float = 0.0
    """Yaw of the lidar's 0° direction in base_link, counter-clockwise degrees."""
    range_min: float = Field(0.15, ge=0.0)
    range_max: float = Field(12.0, gt=0.0)
    motor_pwm: int = Field(660, ge=0, le=1023)
    scan_mode: Literal["standard", "express"] = "standard"
    """SCAN (5-byte samples) or legacy EXPRESS_SCAN (84-byte capsules, fw ≥ 1.17)."""
    sample_timeout_s: float = Field(1.0, gt=0.0)
    """No sample for this long: re-check health, restart the scan (§1.10 step 4)."""
    request_timeout_s: float = Field(1.0, gt=0.0)
    """No answer to a request for this long: the link is stalled, reopen the port."""
    reconnect_max_s: float = Field(5.0, gt=0.0)
