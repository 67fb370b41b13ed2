"""The pure part of the safety layer: the velocity mux and the bumper/cliff latch.

:class:`Mux` picks the freshest command of the highest-priority source; :class:`SafetyLatch`
turns bumper, cliff and wheel-drop reports into a stop, a back-off and events. Both take
the time as an argument, so that the tests drive them without a clock.
"""

from __future__ import annotations

import enum
import math

from robotd.frames import Pose2D
from robotd.messages import (
    Bumper,
    SafetyEvent,
    VelocityCommand,
    VelocitySource,
)
from robotd.nav.config import SafetyConfig


class Mux:
    """Priority mux: the freshest command of the highest-priority source not timed out."""

    def __init__(self, timeouts: dict[VelocitySource, float]) -> None:
        self.timeouts = timeouts
        self._last: dict[VelocitySource, tuple[float, VelocityCommand]] = {}

    @classmethod
    def from_config(cls, cfg: SafetyConfig) -> Mux:
        return cls(
            {
                VelocitySource.SAFETY: cfg.safety_timeout_s,
                VelocitySource.TELEOP: cfg.teleop_timeout_s,
                VelocitySource.CONTROLLER: cfg.controller_timeout_s,
            }
        )

    def offer(self, cmd: VelocityCommand, now: float) -> None:
        """Record ``cmd``, received at ``now`` (arrival time: stamps of other clocks lie)."""
        if math.isfinite(cmd.v) and math.isfinite(cmd.omega):
            self._last[cmd.source] = (now, cmd)

    def clear(self) -> None:
        """Forget every command (a hazard began: nothing from before it may resume)."""
        self._last.clear()

    def winner(self, now: float) -> VelocityCommand | None:
        for source in sorted(self._last, reverse=True):
            received, cmd = self._last[source]
            if now - received <= self.timeouts.get(source, 0.0):
                return cmd
        return None


class Hazard(enum.Enum):
    CLEAR = "clear"
    BACKOFF = "backoff"
    """Bumper pressed: stopped, then reversing."""
    HOLD = "hold"
    """Bumper still pressed after the back-off: stay stopped."""
    FLOOR = "floor"
    """Cliff or wheel drop: stopped while it lasts."""


class SafetyLatch:
    """The bumper/cliff/wheel-drop state machine. Pure: times and poses come in as arguments.

    Back-off: one stop at the press, then ``−backoff_speed`` until odometry shows
    ``backoff_distance`` travelled (or, without odometry, the time it takes at that speed;
    with odometry, at most three times that, for a base that does not move).
    """

    def __init__(self, cfg: SafetyConfig) -> None:
        self.config = cfg
        self.state = Hazard.CLEAR
        self._since = 0.0
        self._start_pose: Pose2D | None = None
        self._stopped_once = False
        self._pressed = False

    def _nominal_s(self) -> float:
        return self.config.backoff_distance / self.config.backoff_speed

    def on_bumper(self, msg: Bumper, now: float, odom: Pose2D | None) -> list[SafetyEvent]:
        """Update from one feedback packet; the events to publish."""
        events: list[SafetyEvent] = []
        self._pressed = msg.pressed
        floor = bool(msg.cliff or msg.wheel_drop)
        if floor and self.state is not Hazard.FLOOR:
            self.state = Hazard.FLOOR
            detail = _describe(msg)
            events.append(SafetyEvent(now, "cliff" if msg.cliff else "wheel_drop", detail))
        elif not floor and self.state is Hazard.FLOOR:
            self.state = Hazard.CLEAR
            events.append(SafetyEvent(now, "floor", "cliff and wheel drop cleared", False))
        if self.state is Hazard.FLOOR:
            return events
        if msg.pressed and self.state is Hazard.CLEAR:
            self.state = Hazard.BACKOFF
            self._since = now
            self._start_pose = odom
            self._stopped_once = False
            events.append(
                SafetyEvent(
                    now,
                    "bumper",
                    f"{_describe(msg)}: stop, back off {self.config.backoff_distance:.2f} m",
                )
            )
        elif not msg.pressed and self.state is Hazard.HOLD:
            self.state = Hazard.CLEAR
            events.append(SafetyEvent(now, "bumper", "released", False))
        return events

    def command(
        self, now: float, odom: Pose2D | None
    ) -> tuple[VelocityCommand | None, list[SafetyEvent]]:
        """The override for this instant (None: let the mux decide) and any events."""
        if self.state in (Hazard.FLOOR, Hazard.HOLD):
            return VelocityCommand.stop(now), []
        if self.state is not Hazard.BACKOFF:
            return None, []
        if not self._stopped_once:
            self._stopped_once = True
            return VelocityCommand.stop(now), []
        elapsed = now - self._since
        if self._start_pose is not None and odom is not None:
            moved = math.hypot(odom.x - self._start_pose.x, odom.y - self._start_pose.y)
            done = moved >= self.config.backoff_distance or elapsed >= 3.0 * self._nominal_s()
        else:
            moved = self.config.backoff_speed * elapsed
            done = elapsed >= self._nominal_s()
        if not done:
            return VelocityCommand(now, -self.config.backoff_speed, 0.0, VelocitySource.SAFETY), []
        self.state = Hazard.HOLD if self._pressed else Hazard.CLEAR
        event = SafetyEvent(now, "bumper", f"backed off {moved:.2f} m, stopped", self._pressed)
        return VelocityCommand.stop(now), [event]


def _describe(msg: Bumper) -> str:
    parts = []
    if msg.bumper:
        parts.append(f"bumper {msg.bumper!r}")
    if msg.cliff:
        parts.append(f"cliff {msg.cliff!r}")
    if msg.wheel_drop:
        parts.append(f"wheel drop {msg.wheel_drop!r}")
    return ", ".join(parts) or "none"
