"""The mission: goal sequencing and simple circumvention (the report's send_goal node,
§3.2.2 and §3.2.4).

The plan is ``nav.goals`` ((d, θ°) in order) or, failing that, one full circle in
``nav.circle_steps`` steps at the radius where the robot stands when the centre becomes
known. A goal from anyone else (``robotd ctl goal``) replaces the plan; ``robotd ctl stop``
ends it. A centre the operator clicks once the mission is over (or one clicked elsewhere)
starts a new circle about it.

Places. Every waypoint is kept as a place: its distance and its bearing about the centre in
the centre frame (θ plus the depart point's bearing when the plan was made), and each goal
goes out with the depart bearing its θ is measured from (``NavGoal.depart_bearing``). So a
depart point adopted later (§3.2.4) moves neither the waypoints nor the goal under way, and
nothing has to be re-sent when it moves.

The mission's state (goals reached of total, detours, completed or given up and why, its
start and end) goes out on MISSION at every change and is saved in the state store under
"mission", so a restarted daemon resumes its plan where it was, if the centre is the same.

Detours. When navigation reports BLOCKED on the current goal, the planner detours (§3.2.2,
last paragraph: "decreasing or increasing the distance towards the center and then
continuing the movement along the circle"): change radius by ``circumvent_offset`` from
where the robot was blocked, away from the side the lidar saw the obstacle on, or else
outwards (on an inner circle the lidar guard's forward sector looks outwards, across the
obstacle's circle: an inner detour is stopped by the very obstacle it goes round); travel
``circumvent_pass`` metres (of the goal's circle) the goal's way round; come back to the
goal's radius. Blocked coming back, the obstacle reaches further along: pass on as far
again, up to ``MAX_EXTENSIONS`` times; blocked passing, it is wider than the offset: step
out by half the offset more, up to ``MAX_WIDENINGS`` times; blocked stepping out half-way
or further (something else stands out there), pass where it is. Otherwise the other side
is tried; if both fail, the planner gives up, and tries the goal again ``retry_s`` later (up
to ``max_retries`` times: what blocked both sides may have been robots), else waits for the
operator. Waypoints the detour
went past count as reached. A WAITING robot (blind, or a robot ahead) is not blocked: no
detour.

:class:`Planner` is pure; :class:`~robotd.nav.planner.plugin.PlannerPlugin` wires it to the
bus and the store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from robotd.config import RobotConfig
from robotd.frames import wrap_angle
from robotd.messages import (
    MissionStatus,
    NavGoal,
    NavState,
    NavStatus,
)
from robotd.nav.controller import TWO_PI, remaining_angle

OPERATOR_STOP = "stopped by the operator"


MAX_EXTENSIONS = 2
"""Times a detour passes on further when coming back is blocked, before the other side."""


MAX_WIDENINGS = 2
"""Times a detour steps out by half the offset more when passing is blocked."""


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A place on the circles: distance to the centre, bearing about it in the centre frame,
    and the way round to it (+1 counter-clockwise, −1 clockwise, 0 the shorter way)."""

    d: float
    phi: float
    direction: int = 0


@dataclass
class Planner:
    """The mission and the detour around an obstacle, driven by NavStatus messages."""

    offset: float
    pass_arc: float
    min_d: float
    passed_tol: float = math.radians(20.0)
    """A goal this far behind the robot along its direction has been passed (as the
    controller's ``passed_tol_deg``)..."""
    on_circle: float = 0.09
    """... if the robot is this close to the goal's radius (the controller's 3·d_tol)."""
    plan: list[Waypoint] = field(default_factory=list)
    index: int = 0
    detour: list[Waypoint] = field(default_factory=list)
    side: int = 0
    """Side of the detour in progress: −1 inwards, +1 outwards, 0 none."""
    tried: set[int] = field(default_factory=set)
    base_d: float = 0.0
    """Radius where the robot was first blocked on the current goal."""
    block_phi: float = 0.0
    """Bearing where the robot was first blocked on the current goal."""
    d_off: float = 0.0
    """Radius of the detour in progress."""
    swept: float = 0.0
    """Angle from where it was blocked to where the detour comes back, radians."""
    extensions: int = 0
    widenings: int = 0
    detours: int = 0
    gave_up: str = ""
    started: float | None = None
    finished: float | None = None
    current_id: int = 0
    issued: set[int] = field(default_factory=set)
    next_id: int = 1
    retry_s: float = 30.0
    """After giving up, try the goal again this much later..."""
    max_retries: int = 4
    """... this many times (a robot that blocked every way round may have moved on)."""
    retries: int = 0
    depart_bearing: float | None = None
    """Where θ = 0 lies about the centre now (centre frame), from the frame tree."""
    here: tuple[float, float] | None = None
    """The robot's (d, bearing) about the centre now."""

    @property
    def completed(self) -> bool:
        return bool(self.plan) and self.index >= len(self.plan) and not self.gave_up

    def locate(self, d: float, phi: float, depart_bearing: float) -> None:
        self.here = (d, phi)
        self.depart_bearing = depart_bearing

    def set_plan(self, plan: list[Waypoint], now: float) -> NavGoal | None:
        """A new mission: start it."""
        self.plan, self.index = list(plan), 0
        self._reset_detour()
        self.detours, self.gave_up, self.retries = 0, "", 0
        self.started, self.finished = now, None
        return self._issue(now)

    def adopt(self, goal: NavGoal, now: float) -> None:
        """A goal someone else sent: it becomes the whole mission (already on its way)."""
        bearing = goal.depart_bearing if goal.depart_bearing is not None else self.depart_bearing
        self.plan = [Waypoint(goal.d, wrap_angle(goal.theta + (bearing or 0.0)), goal.direction)]
        self.index = 0
        self._reset_detour()
        self.detours, self.gave_up, self.retries = 0, "", 0
        self.started, self.finished = now, None
        self.current_id = goal.goal_id

    def stop(self, now: float) -> None:
        """The operator's stop: the mission ends here, whatever was left of it (and no
        more tries after a give-up)."""
        self._reset_detour()
        self.current_id = 0
        if self.plan and not self.completed:
            self.gave_up = OPERATOR_STOP
            self.finished = now if self.finished is None else self.finished

    def _reset_detour(self) -> None:
        self.detour, self.side, self.tried = [], 0, set()
        self.swept, self.extensions, self.widenings = 0.0, 0, 0

    def _target(self) -> Waypoint | None:
        if self.detour:
            return self.detour[0]
        return self.plan[self.index] if self.index < len(self.plan) else None

    def _issue(self, now: float) -> NavGoal | None:
        target = self._target()
        if target is None:
            self.current_id = 0
            if self.completed and self.finished is None:
                self.finished = now
            return None
        goal_id = self.next_id
        self.next_id += 1
        self.issued.add(goal_id)
        self.current_id = goal_id
        bearing = self.depart_bearing or 0.0
        theta = wrap_angle(target.phi - bearing)
        return NavGoal(now, target.d, theta, None, target.direction, goal_id, bearing)

    def resume(self, now: float) -> NavGoal | None:
        """Send the goal the mission is at (after a restart), if it has one."""
        if self.gave_up or self.completed:
            return None
        return self._issue(now)

    def on_status(self, status: NavStatus) -> NavGoal | None:
        """The next goal to send, if this status ends the current one (or it is time to
        try again after giving up: what blocked every way round may have been a robot)."""
        if self.retry_due(status.stamp):
            self.retries += 1
            self.gave_up, self.finished = "", None
            return self._issue(status.stamp)
        if self.current_id == 0 or status.goal_id != self.current_id:
            return None
        if status.state is NavState.REACHED:
            self._reached()
            return self._issue(status.stamp)
        if status.state is NavState.BLOCKED:
            return self._circumvent(status)
        return None

    def _reached(self) -> None:
        if not self.detour:
            self.index += 1
            self._reset_detour()
            return
        self.detour.pop(0)
        if not self.detour:  # back on the goal's circle past the obstacle
            self._skip_passed()
            self._reset_detour()

    def _skip_passed(self) -> None:
        """Count as reached the waypoints the detour in progress went past (those behind the
        robot by no more than the detour swept)."""
        if self.here is None:
            return
        while self.index < len(self.plan):
            goal = self.plan[self.index]
            direction = self._direction(goal)
            behind = -direction * remaining_angle(self.here[1], goal.phi, -direction)
            if behind > self.swept + self.passed_tol:
                return
            self.index += 1

    def _direction(self, goal: Waypoint) -> int:
        """The way round to ``goal`` from here (its own, or the shorter one)."""
        if goal.direction or self.here is None:
            return goal.direction or 1
        return 1 if remaining_angle(self.here[1], goal.phi, 0) >= 0.0 else -1

    def _circumvent(self, status: NavStatus) -> NavGoal | None:
        if self.detour:
            self._skip_passed()
            if self.index >= len(self.plan):  # the detour went past the last goal
                self._reset_detour()
                return self._issue(status.stamp)
        goal = self.plan[self.index] if self.index < len(self.plan) else None
        if goal is None or status.reason.startswith("invalid goal") or self.here is None:
            self._give_up(status.reason, status.stamp)
            return None
        d_here, phi_here = self.here
        direction = self._direction(goal)
        rest = remaining_angle(phi_here, goal.phi, direction)
        if direction * rest > TWO_PI - self.passed_tol:
            rest -= direction * TWO_PI
        on_circle = abs(d_here - goal.d) <= self.on_circle
        if direction * rest <= 0.0 and not self.detour and on_circle:
            # Blocked on the goal's very place, or past it: the goal is reached.
            self._reached()
            return self._issue(status.stamp)
        pass_angle = self.pass_arc / max(self.base_d if self.detour else d_here, self.min_d)
        leg = len(self.detour)  # 3: going out, 2: passing, 1: coming back
        if leg == 1 and self.extensions < MAX_EXTENSIONS:
            # Blocked coming back: the obstacle reaches further along. Pass on, try again.
            self.extensions += 1
            phi_pass = wrap_angle(phi_here + direction * pass_angle)
            self.detour = [
                Waypoint(self.d_off, phi_pass, direction),
                Waypoint(goal.d, phi_pass, 0),
            ]
            return self._detour_set(phi_pass, direction, status.stamp)
        out_by = (d_here - self.base_d) * self.side
        if leg == 3 and out_by >= self.offset / 2.0:
            # Blocked stepping out, half-way or further: pass at this offset, not the whole.
            self.d_off = d_here
            phi_pass = wrap_angle(phi_here + direction * pass_angle)
            self.detour = [Waypoint(d_here, phi_pass, direction), Waypoint(goal.d, phi_pass, 0)]
            return self._detour_set(phi_pass, direction, status.stamp)
        wider = self.d_off + self.side * self.offset / 2.0
        if leg == 2 and self.widenings < MAX_WIDENINGS and wider > self.min_d:
            # Blocked passing: the obstacle is wider than the offset. Step further out.
            self.widenings += 1
            self.d_off = wider
            phi_pass = wrap_angle(phi_here + direction * pass_angle)
            self.detour = [
                Waypoint(wider, phi_here, 0),
                Waypoint(wider, phi_pass, direction),
                Waypoint(goal.d, phi_pass, 0),
            ]
            return self._detour_set(phi_pass, direction, status.stamp)
        if self.side:
            self.tried.add(self.side)
        else:
            self.base_d, self.block_phi = d_here, phi_here  # where it was first blocked
        # Away from what the lidar saw, else outwards first (module docstring).
        first = -status.obstacle_side if self.side == 0 and status.obstacle_side else 1
        sides = [first, -first] if self.base_d - self.offset > self.min_d else [1]
        untried = [s for s in sides if s not in self.tried]
        if not untried:
            self._give_up(status.reason, status.stamp)
            return None
        side = untried[0]
        # The detour starts from where the robot is now, but always returns to the goal's radius.
        self.side, self.extensions, self.widenings = side, 0, 0
        self.d_off = self.base_d + side * self.offset
        phi_pass = wrap_angle(phi_here + direction * pass_angle)
        self.detours += 1
        self.detour = [
            Waypoint(self.d_off, phi_here, 0),
            Waypoint(self.d_off, phi_pass, direction),
            Waypoint(goal.d, phi_pass, 0),
        ]
        return self._detour_set(phi_pass, direction, status.stamp)

    def _detour_set(self, phi_pass: float, direction: int, now: float) -> NavGoal | None:
        """The detour's legs are set: note how far round it goes, send its first leg."""
        self.swept = direction * remaining_angle(self.block_phi, phi_pass, direction)
        return self._issue(now)

    def retry_due(self, now: float) -> bool:
        """Given up on an obstacle ``retry_s`` ago, with retries left."""
        return (
            bool(self.gave_up)
            and self.gave_up != OPERATOR_STOP
            and not self.gave_up.startswith("invalid goal")
            and self.retries < self.max_retries
            and self.finished is not None
            and now - self.finished >= self.retry_s
            and self.index < len(self.plan)
        )

    def _give_up(self, reason: str, now: float) -> None:
        self.gave_up = reason or "blocked"
        self.finished = now
        self._reset_detour()
        self.current_id = 0

    def mission(self, now: float) -> MissionStatus:
        return MissionStatus(
            now,
            self.index,
            len(self.plan),
            self.detours,
            self.completed,
            self.gave_up,
            self.started,
            self.finished,
        )

    # -- persistence ---------------------------------------------------------------------
    def progress_key(self) -> tuple[Any, ...]:
        """Changes whenever what :meth:`to_state` saves does (times aside)."""
        return (
            self.index,
            tuple(self.plan),
            tuple(self.detour),
            self.side,
            self.d_off,
            self.extensions,
            self.widenings,
            self.retries,
            self.detours,
            self.gave_up,
            self.started is None,
            self.finished is None,
        )

    def to_state(self, mono: float, wall: float) -> dict[str, Any]:
        """The mission as JSON; its times on the wall clock (``mono`` and ``wall`` are now
        on both clocks), which outlives the process."""

        def wall_of(t: float | None) -> float | None:
            return None if t is None else wall - (mono - t)

        return {
            "plan": [[w.d, w.phi, w.direction] for w in self.plan],
            "index": self.index,
            "detour": [[w.d, w.phi, w.direction] for w in self.detour],
            "side": self.side,
            "tried": sorted(self.tried),
            "base_d": self.base_d,
            "block_phi": self.block_phi,
            "d_off": self.d_off,
            "swept": self.swept,
            "extensions": self.extensions,
            "widenings": self.widenings,
            "retries": self.retries,
            "detours": self.detours,
            "gave_up": self.gave_up,
            "started": wall_of(self.started),
            "finished": wall_of(self.finished),
        }

    def load_state(self, saved: dict[str, Any], mono: float, wall: float) -> None:
        """Take a mission saved by :meth:`to_state`; ValueError (naming the field) if it is
        not one, leaving this planner as it was."""

        def waypoints(key: str) -> list[Waypoint]:
            rows = saved.get(key)
            if not isinstance(rows, list):
                raise ValueError(f"{key}: not a list")
            out = []
            for row in rows:
                if not (isinstance(row, list) and len(row) == 3):
                    raise ValueError(f"{key}: not [d, phi, direction] rows")
                d, phi, direction = (finite_number(v, key) for v in row)
                if not (d > 0.0 and direction in (-1, 0, 1)):
                    raise ValueError(f"{key}: bad waypoint {row}")
                out.append(Waypoint(d, phi, int(direction)))
            return out

        def mono_of(key: str) -> float | None:
            value = saved.get(key)
            return None if value is None else mono - (wall - finite_number(value, key))

        plan, detour = waypoints("plan"), waypoints("detour")
        index = int(finite_number(saved.get("index"), "index"))
        if not 0 <= index <= len(plan):
            raise ValueError(f"index: {index} outside the plan of {len(plan)}")
        tried = saved.get("tried")
        if not (isinstance(tried, list) and set(tried) <= {-1, 1}):
            raise ValueError("tried: not a list of sides")
        side = int(finite_number(saved.get("side"), "side"))
        gave_up = saved.get("gave_up")
        if side not in (-1, 0, 1) or not isinstance(gave_up, str):
            raise ValueError("side or gave_up: malformed")
        started, finished = mono_of("started"), mono_of("finished")
        base_d = finite_number(saved.get("base_d"), "base_d")
        block_phi = finite_number(saved.get("block_phi"), "block_phi")
        d_off = finite_number(saved.get("d_off"), "d_off")
        swept = finite_number(saved.get("swept"), "swept")
        extensions = int(finite_number(saved.get("extensions"), "extensions"))
        widenings = int(finite_number(saved.get("widenings"), "widenings"))
        retries = int(finite_number(saved.get("retries"), "retries"))
        detours = int(finite_number(saved.get("detours"), "detours"))
        self.plan, self.index, self.detour = plan, index, detour
        self.side, self.tried, self.base_d = side, set(tried), base_d
        self.block_phi, self.d_off, self.swept = block_phi, d_off, swept
        self.extensions, self.widenings, self.retries = extensions, widenings, retries
        self.detours, self.gave_up = detours, gave_up
        self.started, self.finished = started, finished


def finite_number(value: Any, key: str) -> float:
    """A saved number, or ValueError: the store is read back from disk, never trusted."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{key}: not a finite number")
    return float(value)


def plan_from_config(
    robot: RobotConfig, d0: float, phi0: float, depart_bearing: float
) -> list[Waypoint]:
    """``nav.goals`` in order (θ from the depart point in use now), else one full
    counter-clockwise circle in ``circle_steps`` from where the robot stands."""
    nav = robot.nav
    if nav.goals:
        return [
            Waypoint(d, wrap_angle(math.radians(theta_deg) + depart_bearing), 0)
            for d, theta_deg in nav.goals
        ]
    n = nav.circle_steps
    return [Waypoint(d0, wrap_angle(phi0 + TWO_PI * k / n), 1) for k in range(1, n + 1)]
