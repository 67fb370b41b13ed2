"""What the device emulators ask of the world behind them.

The emulators speak the devices' bytes; a *source* decides what those bytes say. Tests use
scripted sources; the simulated world implements the same protocols for every robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, eq=False)
class LidarRevolution:
    """One revolution as the lidar measures it: its own clockwise angle convention.

    ``angles_deg`` in [0, 360), clockwise seen from above, 0 = the lidar's forward mark;
    ``distances_mm`` 0 for no return; ``quality`` 0..63.
    """

    angles_deg: npt.NDArray[np.float64]
    distances_mm: npt.NDArray[np.float64]
    quality: npt.NDArray[np.uint8]


class LidarSource(Protocol):
    scan_rate_hz: float

    def revolution(self, t: float) -> LidarRevolution:
        """The revolution that starts at time ``t`` (the emulator's monotonic clock)."""
        ...


@dataclass(frozen=True, slots=True)
class BaseFeedback:
    """The base's sensors at one 50 Hz feedback instant.

    Encoder ticks are cumulative integers (the emulator wraps them to u16); the heading is
    what the gyro reports (radians, counter-clockwise, drift included).
    """

    left_ticks: int
    right_ticks: int
    heading_rad: float
    rate_rad_s: float
    bumper: int = 0
    cliff: int = 0
    wheel_drop: int = 0


class BaseSource(Protocol):
    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        """Wheel speeds the base's firmware derived from the last Base Control command."""
        ...

    def feedback(self, t: float) -> BaseFeedback:
        """The sensor state at time ``t``."""
        ...
