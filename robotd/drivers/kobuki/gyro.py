"""The Kobuki gyro's bias, learned while the base stands still (docs/slam.md, "The gyro's
bias").

The base calibrates its gyro once, at power-up; what bias is left turns the odometry's
heading by a degree or two a minute (the sim's gyro: σ 1°/min, wandering). Nothing else
corrects it in a round or bare room, where a scan does not pin the rotation, so merges there
are off by what the robots' headings drifted apart. The only time the bias shows alone is
when the wheels do not turn: then the base is not rotating, and whatever the gyro reads is
its bias. So each stand (no encoder tick for :data:`SETTLE_S` and more) measures it, block
by block (:data:`BLOCK_S`), and while standing the heading is held instead of drifting.

A block in which the gyro turned more than a bias explains (someone lifted the robot and
turned it, or it skidded on the spot) is not a measurement: the heading takes up that turn
and the stand settles afresh. Old stands count less (:data:`MEMORY_S`), as the bias wanders
with temperature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SETTLE_S = 0.5
"""Zero encoder ticks this long before a stand counts. A turn on the spot slow enough to
tick less than once in this time (ω < 0.0015 rad/s) is one the controller never drives."""
BLOCK_S = 1.0
"""A stand is measured in blocks this long, each a measurement or a turn on its own."""
TURNED_RAD = 0.02
"""A block whose gyro turned more than this beyond the bias is a turn at once."""
MAX_BIAS_RAD_S = 0.005
"""No bias is this large (0.3°/s, 17°/min, eight times the worst Kobuki's maintainers
expect): a whole block turning faster than this was a turn."""
MEMORY_S = 300.0
"""A stand this old counts 1/e of a new one."""


@dataclass
class GyroBias:
    """The bias estimate and the stand being measured; :meth:`step` per feedback packet."""

    calibration_s: float = 10.0
    """Seconds of stand behind the estimate before :attr:`calibrated`."""
    _angle: float = 0.0
    """Gyro turn summed over the blocks of past stands and this one (decayed), rad."""
    _seconds: float = 0.0
    """Their duration (decayed), s: the estimate's weight."""
    _measured_s: float = 0.0
    """Their duration, not decayed: what calibration counts."""
    _still_s: float = 0.0
    """How long the wheels have not turned (settling included), or since the last turn."""
    _block_angle: float = 0.0
    _block_s: float = 0.0

    @property
    def rate(self) -> float:
        """The bias, rad/s (0 before any stand)."""
        return self._angle / self._seconds if self._seconds > 0.0 else 0.0

    @property
    def learned_s(self) -> float:
        """Seconds of stand measured in this odom frame."""
        return self._measured_s

    @property
    def weight_s(self) -> float:
        """Seconds of stand behind :attr:`rate`, older ones counting less."""
        return self._seconds

    @property
    def calibrated(self) -> bool:
        """Enough stand measured (it stays so for as long as the odom frame lasts)."""
        return self._measured_s >= self.calibration_s

    def step(self, dt: float, gyro_turn: float, still: bool) -> float:
        """The heading change for one packet: ``gyro_turn`` (rad) less the bias over ``dt``,
        or 0 while standing; ``still`` when neither encoder ticked."""
        if dt <= 0.0:
            return gyro_turn
        decay = math.exp(-dt / MEMORY_S)
        self._angle *= decay
        self._seconds *= decay
        if not still:
            held = self._end_block(early=True)
            self._still_s = 0.0
            return held + gyro_turn - self.rate * dt
        self._still_s += dt
        if self._still_s <= SETTLE_S:
            return gyro_turn - self.rate * dt
        self._block_angle += gyro_turn
        self._block_s += dt
        if abs(self._block_angle - self.rate * self._block_s) > TURNED_RAD:
            return self._end_block(early=True)
        return self._end_block(early=False) if self._block_s >= BLOCK_S else 0.0

    def _end_block(self, early: bool) -> float:
        """Close the block (at its full length, or early: the wheels moved, or it turned):
        a measurement if it turned no faster than a bias, else the turn the held heading
        missed, returned (and the stand settles afresh)."""
        angle, seconds = self._block_angle, self._block_s
        self._block_angle = self._block_s = 0.0
        if seconds <= 0.0:
            return 0.0
        unexplained = angle - self.rate * seconds
        if abs(unexplained) > MAX_BIAS_RAD_S * max(seconds, BLOCK_S):
            self._still_s = 0.0
            return unexplained
        if early and seconds < BLOCK_S:
            return 0.0  # too short to weigh; what it held is a bias's share of a second
        self._angle += angle
        self._seconds += seconds
        self._measured_s += seconds
        return 0.0

    @property
    def saved(self) -> tuple[float, float, float]:
        """What a restarted daemon needs (:meth:`restore`): the rate, its weight and the
        seconds measured."""
        return (self.rate, self._seconds, self._measured_s)

    def restore(self, rate: float, weight_s: float, learned_s: float) -> None:
        """Take up an estimate a previous run saved (:attr:`saved`; the same base, not
        power-cycled)."""
        self._block_angle = self._block_s = self._still_s = 0.0
        self._seconds = max(0.0, weight_s)
        self._angle = rate * self._seconds
        self._measured_s = max(0.0, learned_s)
