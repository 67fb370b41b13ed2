"""The ``nav`` section and its sub-sections: the controller, the guards, the safety layer,
the traffic rules, and the mission (centre, goals, detours, the control socket).
"""

from __future__ import annotations

from pydantic import Field

from robotd.section import Section


class ControllerConfig(Section):
    """Gains and tolerances of the circular controller, eqs. 3.1-3.8."""

    rate_hz: float = Field(10.0, gt=0.0)
    speed: float = Field(0.15, gt=0.0)
    """|v| along the circle, m/s (a goal may override it)."""
    min_speed: float = Field(0.02, gt=0.0)
    """Floor of the slow-down ramp before a target, m/s."""
    approach_gain: float = Field(1.0, gt=0.0)
    """Slow-down ramp: |v| <= approach_gain · remaining distance (1/s)."""
    p_or: float = Field(1.5, gt=0.0)
    """Orientation gain P_or of eq. 3.2 (1/s)."""
    p_dist: float = Field(5.0, gt=0.0)
    """Distance gain P_dist of eq. 3.4 (rad/s per metre)."""
    i_dist: float = Field(0.5, ge=0.0)
    """Integral gain I_dist of eq. 3.4, on Σ ε·Δt (rad/s per metre·second)."""
    i_limit: float = Field(1.0, gt=0.0)
    """Anti-windup: |I_dist · Σε| never exceeds this (rad/s)."""
    p_radius: float = Field(1.5, gt=0.0)
    """Gain P_radius of eq. 3.8 (1/s)."""
    radius_speed: float = Field(0.1, gt=0.0)
    align_tol_deg: float = Field(5.0, gt=0.0)
    """A radius change drives forward once |β| is below this (eqs. 3.6-3.7)."""
    orient_tol_deg: float = Field(2.0, gt=0.0)
    """At the target, the camera faces the centre to within this (|α|, eq. 3.1)."""
    d_tol: float = Field(0.03, gt=0.0)
    """A radius change ends within this of d_target, metres."""
    theta_tol_deg: float = Field(0.25, gt=0.0)
    """A move along the circle ends within this of θ_target."""
    passed_tol_deg: float = Field(20.0, ge=0.0, lt=180.0)
    """A goal this far behind the robot along its imposed direction has been passed (it is
    reached), not a lap ahead: a goal re-sent just after the robot went by, a robot that
    came back a little off where it stopped."""
    max_omega: float = Field(1.5, gt=0.0)
    pose_timeout_s: float = Field(0.75, gt=0.0)
    """No motion at all (turning included) while SLAM's latest pose is older than this."""
    odom_timeout_s: float = Field(0.5, gt=0.0)
    """No motion at all while the base's latest odometry is older than this."""


class GuardsConfig(Section):
    """The obstacle guards of §3.2.2."""

    robot_radius: float = Field(0.18, gt=0.0)
    margin: float = Field(0.05, ge=0.0)
    erode_cells: int = Field(2, ge=1)
    """Side of the square erosion element, cells: 2 drops lone cells and one-cell specks
    but keeps walls two cells thick; 1 keeps every occupied cell."""
    occupied_threshold: int = Field(65, ge=0, le=100)
    lookahead: float = Field(0.1, gt=0.0)
    """The map guard checks the inflated cell this far along the motion."""
    sector_deg: float = Field(90.0, gt=0.0, le=360.0)
    """Full width of the lidar guard's sector around the motion direction; ±45° spans
    ±0.2 m at 0.3 m, about the base's width, so a Turtlebot in the way shows its shafts."""
    sector_range: float = Field(0.5, gt=0.0)
    sector_min_points: int = Field(3, ge=1)
    flank_deg: float = Field(180.0, gt=0.0, le=360.0)
    """Full width of the close flank check: the whole half-plane the robot moves into."""
    flank_range: float = Field(0.30, gt=0.0)
    """Returns this close (from the lidar) anywhere in the flank sector block motion too:
    a robot parked beside the path touches the base's side, outside the narrow sector."""
    scan_timeout_s: float = Field(0.3, gt=0.0)
    """Blind: no revolution ended for this long (beyond the last one's end), the robot
    holds still, turning included, and waits for the lidar (not an obstacle: no detour)."""


class SafetyConfig(Section):
    backoff_distance: float = Field(0.10, ge=0.0)
    backoff_speed: float = Field(0.1, gt=0.0)
    odom_timeout_s: float = Field(0.5, gt=0.0)
    """A back-off measures its distance on odometry no older than this; otherwise it
    reverses only for the nominal time (distance / speed)."""
    mux_rate_hz: float = Field(20.0, gt=0.0)
    """The mux re-sends its winner at this rate (feeds the base's deadman)."""
    safety_timeout_s: float = Field(0.5, gt=0.0)
    teleop_timeout_s: float = Field(0.5, gt=0.0)
    controller_timeout_s: float = Field(0.5, gt=0.0)


class TrafficConfig(Section):
    """Robots that share the circles (robotd/nav/traffic.py): spacing and waiting."""

    spacing: float = Field(0.8, gt=0.0)
    """Arc (centre to centre, metres) kept behind a robot ahead on the same circle, and
    kept clear around the point where a radius change joins a circle; at most 3/4 of the
    circumference shared out among the robots on it, so a ring of waits cannot close."""
    follow_gain: float = Field(0.5, gt=0.0)
    """|v| at most this times the room left before the spacing (1/s): a smooth follower."""
    peer_timeout_s: float = Field(6.0, gt=0.0)
    """A peer whose last position is older than this is unknown (the guards still see it)."""
    parked_s: float = Field(20.0, gt=0.0)
    """A peer that has not moved for this long is an obstacle like any other: the robot
    stops waiting for it and the planner detours around it."""
    still_m: float = Field(0.05, gt=0.0)
    """Moving less than this between reports is standing still (SLAM jitter is below it)."""


class NavConfig(Section):
    controller: ControllerConfig = ControllerConfig()
    guards: GuardsConfig = GuardsConfig()
    safety: SafetyConfig = SafetyConfig()
    traffic: TrafficConfig = TrafficConfig()
    center: tuple[float, float] | None = None
    """Scene centre in the map frame, if known at start (else set by ``robotd ctl center``)."""
    goals: list[tuple[float, float]] = Field(default_factory=list)
    """(d metres, θ degrees) goals to visit in order once the centre is known."""
    circle_steps: int = Field(0, ge=0)
    """If > 0 and no goals are given, one full circle in this many steps."""
    circumvent_offset: float = Field(0.55, gt=0.0)
    """Radius change of a detour around an obstacle, metres: wider than two robots pass
    side by side without the lidar guard's flank check objecting (flank_range plus a
    robot radius plus the margin, 0.53 m), so a detour can pass a parked robot."""
    circumvent_pass: float = Field(1.2, gt=0.0)
    """How far a detour goes round before coming back, metres of the goal's circle: from
    where the lidar guard stopped it (0.5 m short) past an object of 0.5 m and the robot."""
    control_socket: str = "robotd.sock"
    """Unix socket for ``robotd ctl``, relative to state_dir unless absolute."""
