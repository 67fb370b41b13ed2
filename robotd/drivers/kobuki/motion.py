"""Motion of the Kobuki base, pure: dead reckoning (§2.8), whether it may continue across a
gap in the feedback, and kobuki_core's acceleration limiter.

**Continuity.** The base counts encoder ticks, its gyro angle and milliseconds from its own
power-up, and keeps counting while nobody listens: across a reopened link (USB unplugged
and replugged, a stalled read) or a restarted daemon, the odom frame carries on from the
last raw counters instead of re-zeroing. It does so only when the first packet after the gap
proves the base was not power-cycled: its clock must have advanced by the gap measured on the
host (a rebooted base restarts its clock at 0, which matches by chance with a probability of
about 2·tolerance/65.536 s, under 1 %), and each wheel's ticks must be reachable at the
base's top speed in that time. Both tests need the gap to stay under the base clock's
65.536 s wrap (:data:`RESUME_MAX_S`). The 16-bit tick difference is unambiguous while each
wheel moved less than 2.8 m unobserved, which the fail-safe chain guarantees: every way the
daemon loses the base ends with a stop (a stop frame at link loss, ``robotd base stop`` after
a death), and 2.8 m take four seconds at full speed. Anything else starts a new frame (a new
``epoch``) where the pose is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from robotd.drivers.kobuki.gyro import GyroBias
from robotd.drivers.kobuki.protocol import (
    FEEDBACK_HZ,
    MAX_SPEED_M_S,
    TICK_TO_RAD,
    WHEEL_BASE_M,
    WHEEL_RADIUS_M,
    CoreSensors,
    Inertia,
)
from robotd.frames import Pose2D, wrap_angle

RESUME_MAX_S = 60.0
"""Longest gap the odom frame continues across: short of the base clock's 65.536 s wrap, so
a whole number of wraps cannot hide a reboot."""
CLOCK_TOLERANCE_S = 0.3
"""How far the base clock may disagree with the host's measure of a gap (the first packet's
age on the wire, the saved packet's age when it was saved)."""
MAX_TICKS_PER_S = MAX_SPEED_M_S / (WHEEL_RADIUS_M * TICK_TO_RAD)
"""A wheel at the base's top speed: about 8,200 ticks/s."""
TICK_SLACK = 50
ARC_AFTER_S = 3.0 / FEEDBACK_HZ
"""Steps longer than this (packets lost, a backlog, a gap) are integrated as an arc rather
than kobuki_core's Euler step: over a long step the heading changes too much for Euler."""


def delta16(now: int, last: int) -> int:
    """Signed difference of two u16 counters (the wrap at 65536)."""
    d = (now - last) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


@dataclass(frozen=True, slots=True)
class Reading:
    """The raw counters of one feedback packet: what the odom frame continues from."""

    timestamp_ms: int
    left: int
    right: int

    @classmethod
    def of(cls, core: CoreSensors) -> Reading:
        return cls(core.timestamp_ms, core.left_encoder, core.right_encoder)


def continuity_break(last: Reading, last_at: float, first: Reading, now: float) -> str | None:
    """Why the counters in ``first`` (a packet read fresh at host time ``now``) cannot carry
    on from ``last`` (produced at host time ``last_at``); None when they can (module doc)."""
    gap = now - last_at
    if not -CLOCK_TOLERANCE_S <= gap <= RESUME_MAX_S:
        return f"the last reading is {gap:.1f} s old (at most {RESUME_MAX_S:.0f} s)"
    base_gap = ((first.timestamp_ms - last.timestamp_ms) & 0xFFFF) / 1000.0
    if abs(base_gap - max(gap, 0.0)) > CLOCK_TOLERANCE_S:
        return f"the base clock advanced {base_gap:.2f} s in {gap:.2f} s (power-cycled?)"
    reach = MAX_TICKS_PER_S * base_gap + TICK_SLACK
    ticks = max(abs(delta16(first.left, last.left)), abs(delta16(first.right, last.right)))
    if ticks > reach:
        return f"the encoders jumped {ticks} ticks in {base_gap:.2f} s (power-cycled?)"
    return None


@dataclass
class BaseClock:
    """When the base produced its packets, in host time.

    Base time (the u16 millisecond stamp, unwrapped) plus the smallest host-minus-base offset
    seen: a packet is never read before it was sent, and the ones read promptly set the
    offset, so a backlog read late (a loop that did not run) still gets its true times. The
    offset may creep up by ``CREEP`` s/s, to follow a base clock slower than the host's.
    """

    CREEP = 1e-4
    _base_s: float | None = None
    _last_ms: int = 0
    _offset: float = 0.0
    _offset_at: float = 0.0

    @property
    def produced_at(self) -> float | None:
        """Host time at which the last observed packet was produced."""
        return None if self._base_s is None else self._base_s + self._offset

    def observe(self, timestamp_ms: int, read_at: float) -> None:
        if self._base_s is None:
            self.anchor(timestamp_ms, read_at)
            return
        base_s = self._base_s + ((timestamp_ms - self._last_ms) & 0xFFFF) / 1000.0
        creep = self._offset + self.CREEP * max(0.0, read_at - self._offset_at)
        self._offset = min(read_at - base_s, creep)
        self._offset_at = read_at
        self._base_s, self._last_ms = base_s, timestamp_ms

    def anchor(self, timestamp_ms: int, produced_at: float) -> None:
        """Start from one packet known to be produced at ``produced_at``."""
        self._base_s, self._last_ms = 0.0, timestamp_ms
        self._offset = self._offset_at = produced_at

    def reset(self) -> None:
        self._base_s = None


@dataclass
class DiffDriveOdometry:
    """kobuki_core's dead reckoning (§2.8): wheel increments from 16-bit encoder deltas,
    an Euler step with the heading before the step, and (kobuki_node's default) the
    heading turned by the gyro's, from its first reading of the frame. Unlike kobuki_node,
    the gyro's bias is learned and taken out, and the heading held, while the wheels stand
    (:mod:`robotd.drivers.kobuki.gyro`).

    ``epoch`` names the odom frame (``Odometry.epoch``); :meth:`restart` begins a new one
    where the pose is, :meth:`restore` takes one up again after a restart.
    """

    wheel_base_m: float = WHEEL_BASE_M
    wheel_radius_m: float = WHEEL_RADIUS_M
    use_gyro_heading: bool = True
    gyro_bias: GyroBias = field(default_factory=GyroBias)
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    epoch: int = 0
    _last: Reading | None = None
    _gyro_offset: float | None = None

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    @property
    def last_reading(self) -> Reading | None:
        return self._last

    @property
    def gyro_offset(self) -> float | None:
        """The gyro angle minus the heading at the last packet (rad): where the next
        packet's gyro turn is measured from."""
        return self._gyro_offset

    def restart(self, epoch: int) -> None:
        """A new odom frame ``epoch`` from where the pose is: the encoder and gyro baselines
        are forgotten (the base was power-cycled, or unobserved for too long)."""
        self.epoch = epoch
        self._last = None
        self._gyro_offset = None
        self.gyro_bias = GyroBias(self.gyro_bias.calibration_s)

    def restore(
        self,
        pose: Pose2D,
        epoch: int,
        last: Reading,
        gyro_offset: float | None,
        gyro_bias: tuple[float, float, float],
    ) -> None:
        """Take up frame ``epoch`` as a previous run left it, with its gyro bias
        (:attr:`GyroBias.saved`); the caller checks the first packet against ``last`` with
        :func:`continuity_break`."""
        self.x, self.y, self.theta = pose.x, pose.y, pose.theta
        self.v = self.omega = 0.0
        self.epoch = epoch
        self._last = last
        self._gyro_offset = gyro_offset
        self.gyro_bias.restore(*gyro_bias)

    def update(self, core: CoreSensors, inertia: Inertia | None) -> bool:
        """Advance by one feedback packet; False for the first packet (baseline only)."""
        gyro = inertia if self.use_gyro_heading else None
        if gyro is not None and self._gyro_offset is None:
            self._gyro_offset = gyro.angle_rad - self.theta
        last = self._last
        self._last = Reading.of(core)
        if last is None:
            return False
        ticks_left = delta16(core.left_encoder, last.left)
        ticks_right = delta16(core.right_encoder, last.right)
        d_left, d_right = ticks_left * TICK_TO_RAD, ticks_right * TICK_TO_RAD
        dt = delta16(core.timestamp_ms, last.timestamp_ms) / 1000.0
        ds = self.wheel_radius_m * (d_left + d_right) / 2.0
        d_theta = self.wheel_radius_m * (d_right - d_left) / self.wheel_base_m
        if gyro is not None and self._gyro_offset is not None:  # set above
            gyro_turn = wrap_angle(gyro.angle_rad - self._gyro_offset - self.theta)
            still = ticks_left == 0 and ticks_right == 0
            d_theta = self.gyro_bias.step(dt, gyro_turn, still)
            omega = gyro.rate_rad_s - self.gyro_bias.rate
        else:
            omega = d_theta / dt if dt > 0 else self.omega
        if dt > ARC_AFTER_S and abs(d_theta) > 1e-9:
            chord = 2.0 * ds / d_theta * math.sin(d_theta / 2.0)
            heading = self.theta + d_theta / 2.0
        else:
            chord, heading = ds, self.theta
        self.x += chord * math.cos(heading)
        self.y += chord * math.sin(heading)
        self.theta = wrap_angle(self.theta + d_theta)
        if gyro is not None:
            self._gyro_offset = gyro.angle_rad - self.theta
        if dt > 0:
            self.v = ds / dt
            self.omega = omega
        return True


def _ramp(current: float, target: float, up: float, down: float) -> float:
    """One limited step from ``current`` toward ``target``: at most ``up`` while moving away
    from zero, ``down`` while moving toward it (never through it in the same step)."""
    delta = target - current
    speeding_up = current == 0.0 or (current > 0.0) == (delta > 0.0)
    step = up if speeding_up else down
    out = current + max(-step, min(step, delta))
    if not speeding_up and out != 0.0 and (out > 0.0) != (current > 0.0):
        return 0.0
    return out


@dataclass
class AccelerationLimiter:
    """kobuki_core's velocity smoother (``acceleration_limiter.hpp``): each command may
    change v and ω by at most accel·dt (or decel·dt) since the last one.

    Two departures, both deliberate. A full stop (v = ω = 0), and whatever the caller
    passes ``at_once`` (the safety layer's stop and back-off), is applied at once:
    kobuki_core ramps them like any command (its safety controller's stop goes through the
    limiter), so a bumper stop at 0.3 m/s would take 0.5 s and 7 cm more into the obstacle,
    and every fail-safe here (bumper, blind lidar, a silent mux, the deadman) ends in a stop
    that must not coast. And the limits apply to the magnitude (speeding up vs slowing
    down) instead of the sign of the change, so reversing is braked like driving forward.
    ``dt`` is capped at ``MAX_STEP_S``, so a command after a pause does not jump.
    """

    linear_accel: float = 0.5
    linear_decel: float = 0.6
    angular_accel: float = 3.5
    angular_decel: float = 4.2
    MAX_STEP_S = 0.1
    v: float = 0.0
    omega: float = 0.0
    _at: float | None = None

    def limit(
        self, v: float, omega: float, now: float, at_once: bool = False
    ) -> tuple[float, float]:
        """The (v, ω) to send now toward the commanded ones."""
        if at_once or (v == 0.0 and omega == 0.0):
            self.v, self.omega, self._at = v, omega, now
            return v, omega
        dt = self.MAX_STEP_S if self._at is None else min(max(now - self._at, 0.0), self.MAX_STEP_S)
        self._at = now
        self.v = _ramp(self.v, v, self.linear_accel * dt, self.linear_decel * dt)
        self.omega = _ramp(self.omega, omega, self.angular_accel * dt, self.angular_decel * dt)
        return self.v, self.omega

    def reset(self, now: float | None = None) -> None:
        """The base is stopped (a stop was sent, the link was lost)."""
        self.v = self.omega = 0.0
        self._at = now
