"""The circular controller of §3.2.1: motion along a circle, radius change, and their sequence.

Pure: :func:`step` maps (config, state, observation, Δt) to body velocities and a new state;
no clocks, no bus. The plugin feeds it the frames and publishes what it returns.

Conventions (ROS axes): base_link x forward, y left, ω counter-clockwise. Eq. 3.1 makes
α = 0 when the centre lies on the robot's +y axis, so the camera (perpendicular to the
forward direction) looks left at the centre and v > 0 goes counter-clockwise about it, which
is the direction of increasing θ (the report's sign rule, :func:`robotd.frames.circle_coordinates`).

The sign of the distance term. Linearising the unicycle about the circle (e = d − d_target,
ψ = α = heading rotated towards the centre): ė = −v·ψ and ψ̇ = ω − v/d. With eq. 3.5 as
printed (ω = −P_or·α + sign(v)·P_dist·ε, ε = d_target − d) this gives
ë + P_or·ė − |v|·P_dist·e = const, which has a positive root: a robot too close to the
centre would be steered further in. The report's frames must have differed from ROS axes in
one sign; with ROS axes the distance part has to enter with the opposite sign,

    ω = P_or·(−α) − sign(v)·(P_dist·ε + I_dist·Σε),

giving ë + P_or·ė + |v|·P_dist·e = const, stable for any positive gains (and with the
integral, stable while P_or·P_dist > I_dist, Routh-Hurwitz). The closed-loop tests check it.

Where a goal is. θ is measured from the depart point, which may move while a goal is under
way (the common depart adopted after a merge, §3.2.4). So :func:`start` turns the goal into
a place, its bearing about the centre in the centre frame (which only the operator's
re-click moves), and from then on the controller counts the angle still to travel by
subtracting each period's change of the robot's own bearing: a goal is reached when that
count reaches zero or goes past it, whatever θ does meanwhile. A goal that lies up to
``passed_tol_deg`` behind the robot along the imposed direction counts as passed at once,
rather than a lap ahead.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

from robotd.frames import (
    BASE_LINK,
    CENTER,
    DEPART,
    FrameError,
    FrameTree,
    Pose2D,
    circle_coordinates,
    wrap_angle,
)
from robotd.nav.config import ControllerConfig

TWO_PI = 2.0 * math.pi
ARRIVE_CONFIRMATIONS = 2
"""θ_target counts as reached when this many consecutive poses say so."""
ALIGN_ZERO_FACTOR = 6.0
"""Along the circle, v falls to 0 when |α| reaches this many alignment tolerances."""


class Phase(enum.Enum):
    IDLE = "idle"
    RADIUS = "radius"
    """Radius change: turn towards/away from the centre (v = 0), then drive (eqs. 3.6-3.8)."""
    CIRCLE = "circle"
    """Motion along the circle at constant |v| (eqs. 3.1-3.5)."""
    ORIENT = "orient"
    """Stopped at the target, turning tangential so the camera faces the centre."""
    REACHED = "reached"


@dataclass(frozen=True, slots=True)
class Observation:
    """Where the robot is with respect to the centre, from the frame tree (§3.2, Fig. 3.5).

    ``xc``, ``yc`` are the centre's coordinates in base_link (x_c_rob, y_c_rob); ``d`` and
    ``theta`` the circle coordinates of base_link; ``phi`` its bearing about the centre in
    the centre frame (θ plus the depart point's bearing).
    """

    d: float
    theta: float
    xc: float
    yc: float
    phi: float = 0.0

    @property
    def depart_bearing(self) -> float:
        """Bearing of the depart point (θ = 0) about the centre, in the centre frame."""
        return wrap_angle(self.phi - self.theta)

    @property
    def alpha(self) -> float:
        """Eq. 3.1: the turn that points the y axis at the centre (x axis tangential)."""
        return math.atan2(self.xc, self.yc)

    def beta(self, inwards: bool) -> float:
        """Eq. 3.6 (towards the centre) or eq. 3.7 (away from it): the turn of the x axis."""
        if inwards:
            return math.atan2(self.yc, self.xc)
        return math.atan2(-self.yc, -self.xc)


def observe(center_base: Pose2D, center_depart: Pose2D) -> Observation:
    """The observation from T_center_base_link and T_center_depart."""
    xc, yc = (float(v) for v in center_base.inverse().apply((0.0, 0.0)))
    d, theta = circle_coordinates(center_base, center_depart)
    return Observation(d, theta, xc, yc, math.atan2(center_base.y, center_base.x))


def observe_tree(tree: FrameTree) -> Observation | None:
    """The observation from the frame tree, or None while the centre is unknown (or the
    robot stands on it): what the controller and the planner both steer by."""
    try:
        center_base = tree.lookup(CENTER, BASE_LINK)
        center_depart = tree.lookup(CENTER, DEPART)
    except FrameError:
        return None
    obs = observe(center_base, center_depart)
    return obs if obs.d > 1e-3 else None


@dataclass(frozen=True, slots=True)
class Target:
    """A goal (d_target, θ_target); ``direction`` +1 counter-clockwise, −1 clockwise, 0 the
    shorter way; ``speed`` |v| along the circle (None: the configured speed);
    ``depart_bearing`` the depart point θ is measured from (None: the one in use at start)."""

    d: float
    theta: float
    speed: float | None = None
    direction: int = 0
    depart_bearing: float | None = None


@dataclass(frozen=True, slots=True)
class ControllerState:
    phase: Phase = Phase.IDLE
    target: Target | None = None
    integral: float = 0.0
    """Σ ε·Δt of eq. 3.4 (metre-seconds)."""
    inwards: bool = False
    """During a radius change: towards the centre (eq. 3.6) rather than away (eq. 3.7)."""
    direction: int = 1
    """During a motion along the circle: sign of v (+1 counter-clockwise)."""
    arrived: int = 0
    """Consecutive periods that found θ_target reached."""
    rest: float = 0.0
    """Angle still to travel to the goal's place, signed along ``direction`` (radians);
    zero or past zero (opposite sign) once there."""
    phi: float = 0.0
    """The robot's bearing about the centre when ``rest`` was last counted."""


@dataclass(frozen=True, slots=True)
class Command:
    v: float
    omega: float
    state: ControllerState

    @property
    def phase(self) -> Phase:
        return self.state.phase


def _clip(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))


def _alignment_factor(cfg: ControllerConfig, angle: float) -> float:
    """1 while |angle| <= align_tol, falling linearly to 0 at ALIGN_ZERO_FACTOR · align_tol."""
    tol = math.radians(cfg.align_tol_deg)
    excess = (abs(angle) - tol) / ((ALIGN_ZERO_FACTOR - 1.0) * tol)
    return max(0.0, min(1.0, 1.0 - excess))


def remaining_angle(theta: float, target: float, direction: int) -> float:
    """Signed angle still to travel from θ to θ_target: in (−π, π] for ``direction`` 0, else
    in [0, 2π) times ``direction`` (the way round is imposed)."""
    delta = wrap_angle(target - theta)
    if direction == 0:
        return -delta if delta == -math.pi else delta
    rest = (direction * (target - theta)) % TWO_PI
    return direction * (rest if rest < TWO_PI else 0.0)  # x % 2π may round up to 2π


def start(cfg: ControllerConfig, target: Target, obs: Observation) -> ControllerState:
    """The state that begins moving to ``target`` from ``obs``: radius change first if the
    distance is off by more than the tolerance, then along the circle (§3.2.1, last paragraph).

    The goal becomes a place (module docstring): the angle to travel is counted from here
    on, and one up to ``passed_tol_deg`` behind the robot is passed, not a lap ahead."""
    depart = obs.depart_bearing if target.depart_bearing is None else target.depart_bearing
    rest = remaining_angle(obs.phi, depart + target.theta, target.direction)
    if target.direction and abs(rest) > TWO_PI - math.radians(cfg.passed_tol_deg):
        rest -= target.direction * TWO_PI
    direction = target.direction or (1 if rest >= 0.0 else -1)
    state = ControllerState(Phase.CIRCLE, target, direction=direction, rest=rest, phi=obs.phi)
    return _enter_radius_or_circle(cfg, state, obs)


def stop() -> ControllerState:
    return ControllerState()


def _enter_radius_or_circle(
    cfg: ControllerConfig, state: ControllerState, obs: Observation
) -> ControllerState:
    target = state.target
    assert target is not None
    error = target.d - obs.d
    if abs(error) > cfg.d_tol:
        return replace(state, phase=Phase.RADIUS, inwards=error < 0.0)
    return _enter_circle(cfg, state, obs)


def _circle_speed(cfg: ControllerConfig, target: Target) -> float:
    return cfg.speed if target.speed is None else abs(target.speed)


def _enter_circle(
    cfg: ControllerConfig, state: ControllerState, obs: Observation
) -> ControllerState:
    target = state.target
    assert target is not None
    if state.rest * state.direction <= math.radians(cfg.theta_tol_deg):
        return replace(state, phase=Phase.ORIENT)
    # Bumpless start: preload the integral with the steady state I_dist·Σε = −|v|/d, the
    # turn rate the circle itself needs, so that the loop does not have to wind it up.
    integral = 0.0
    if cfg.i_dist > 0.0:
        need = -_circle_speed(cfg, target) / max(target.d, 1e-3)
        integral = _clip(need, cfg.i_limit) / cfg.i_dist
    return replace(state, phase=Phase.CIRCLE, integral=integral)


def step(
    cfg: ControllerConfig,
    state: ControllerState,
    obs: Observation,
    dt: float,
    v_limit: float = math.inf,
) -> Command:
    """One control period: velocities for the phase, and the next state. ``v_limit`` caps
    |v| (traffic: a robot ahead), without changing how the robot steers."""
    target = state.target
    if target is None or state.phase in (Phase.IDLE, Phase.REACHED):
        return Command(0.0, 0.0, state)
    state = replace(
        state, rest=state.rest - wrap_angle(obs.phi - state.phi), phi=obs.phi
    )  # the angle travelled since the last period (module docstring)
    if state.phase is Phase.RADIUS:
        return _step_radius(cfg, state, target, obs, v_limit)
    if state.phase is Phase.CIRCLE:
        return _step_circle(cfg, state, target, obs, dt, v_limit)
    return _step_orient(cfg, state, obs)


def _step_radius(
    cfg: ControllerConfig,
    state: ControllerState,
    target: Target,
    obs: Observation,
    v_limit: float,
) -> Command:
    """Eqs. 3.6-3.8: turn with ω = P_radius·β at v = 0 until aligned, then drive forward."""
    radial = target.d - obs.d
    # Done once within tolerance, or once past the target (the sign of the error flipped).
    if abs(radial) <= cfg.d_tol / 2.0 or (radial < 0.0) != state.inwards:
        return _step_after_radius(cfg, _enter_circle(cfg, state, obs), target, obs, v_limit)
    beta = obs.beta(state.inwards)
    omega = _clip(cfg.p_radius * beta, cfg.max_omega)
    v = 0.0
    if abs(beta) < math.radians(cfg.align_tol_deg):
        v = min(cfg.radius_speed, max(cfg.min_speed, cfg.approach_gain * abs(radial)), v_limit)
    return Command(v, omega, state)


def _step_after_radius(
    cfg: ControllerConfig, state: ControllerState, target: Target, obs: Observation, v_limit: float
) -> Command:
    if state.phase is Phase.CIRCLE:
        return _step_circle(cfg, state, target, obs, 0.0, v_limit)
    return _step_orient(cfg, state, obs)


def _step_circle(
    cfg: ControllerConfig,
    state: ControllerState,
    target: Target,
    obs: Observation,
    dt: float,
    v_limit: float,
) -> Command:
    """Eqs. 3.1-3.5 (distance term with the stable sign, see the module docstring)."""
    error = target.d - obs.d
    if abs(error) > 3.0 * cfg.d_tol:
        # Pushed far off the circle: change radius again before going on.
        state = replace(state, phase=Phase.RADIUS, inwards=error < 0.0)
        return _step_radius(cfg, state, target, obs, v_limit)
    rest = state.rest * state.direction  # still to go; negative once past
    if rest <= math.radians(cfg.theta_tol_deg):
        # One noisy pose must not end the move: stop, and confirm with the next one.
        if state.arrived + 1 >= ARRIVE_CONFIRMATIONS:
            return _step_orient(cfg, replace(state, phase=Phase.ORIENT, arrived=0), obs)
        return Command(0.0, 0.0, replace(state, arrived=state.arrived + 1))
    state = replace(state, arrived=0)
    speed = _circle_speed(cfg, target)
    v_abs = min(speed, max(cfg.min_speed, cfg.approach_gain * obs.d * rest), v_limit)
    # Not yet tangential (just after a radius change): turn first, drive once |α| is small,
    # or the robot would leave the circle while it turns.
    v_abs *= _alignment_factor(cfg, obs.alpha)
    sign_v = float(state.direction)
    # Anti-windup: clamp the integral term, and do not integrate while ω saturates in the
    # direction the error pushes it (conditional integration).
    integral = state.integral + error * dt
    if cfg.i_dist > 0.0:
        bound = cfg.i_limit / cfg.i_dist
        integral = max(-bound, min(bound, integral))
    omega_or = cfg.p_or * (-obs.alpha)  # eq. 3.2
    omega_dist = cfg.p_dist * error + cfg.i_dist * integral  # eq. 3.4
    omega_raw = omega_or - sign_v * omega_dist  # eq. 3.5, stable sign
    omega = _clip(omega_raw, cfg.max_omega)
    if omega != omega_raw and (omega_raw - omega) * (-sign_v * error) > 0.0:
        integral = state.integral
    return Command(sign_v * v_abs, omega, replace(state, integral=integral))


def _step_orient(cfg: ControllerConfig, state: ControllerState, obs: Observation) -> Command:
    """Stopped at the target: turn until the camera (the y axis) faces the centre (α → 0)."""
    omega, done = turn_to_center(cfg, obs)
    return Command(0.0, omega, replace(state, phase=Phase.REACHED) if done else state)


def turn_to_center(cfg: ControllerConfig, obs: Observation) -> tuple[float, bool]:
    """ω that turns a stopped robot tangential (camera on the centre), and whether it is
    there: what the robot does after an obstacle stopped it (§3.2.2, last paragraph)."""
    alpha = obs.alpha
    if abs(alpha) <= math.radians(cfg.orient_tol_deg):
        return 0.0, True
    return _clip(cfg.p_or * (-alpha), cfg.max_omega), False
