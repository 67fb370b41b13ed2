"""The circular controller in a closed kinematic loop (a noisy unicycle), and its pieces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robotd.frames import Pose2D, depart_pose, wrap_angle
from robotd.nav import controller as C
from robotd.nav.config import ControllerConfig
from robotd.sim.unicycle import Unicycle, UnicycleNoise

CFG = ControllerConfig()
DT = 1.0 / CFG.rate_hz
CENTER = Pose2D(0.7, -1.2, 0.0)  # centre frame in map: translated, same rotation
DEPART = depart_pose(Pose2D(1.5, 0.0, 0.0))  # depart on the +x axis of the centre frame


def run_loop(
    start: Pose2D,
    target: C.Target,
    *,
    seed: int = 0,
    noise: UnicycleNoise | None = None,
    max_steps: int = 4000,
    stop_at_reached: bool = True,
) -> tuple[Unicycle, C.ControllerState, list[tuple[C.Phase, C.Observation]]]:
    """Drive a unicycle (pose in the map frame) with the controller; one command per period,
    applied for the whole period (zero-order hold, as the base does)."""
    world = Unicycle(CENTER @ start, noise or UnicycleNoise(), seed=seed)

    def obs() -> C.Observation:
        return C.observe(CENTER.inverse() @ world.observed_pose(), DEPART)

    state = C.start(CFG, target, obs())
    trace = []
    for _ in range(max_steps):
        cmd = C.step(CFG, state, obs(), DT)
        state = cmd.state
        world.drive(cmd.v, cmd.omega)
        world.advance(world.t + DT)
        trace.append((state.phase, C.observe(CENTER.inverse() @ world.pose, DEPART)))
        if stop_at_reached and state.phase is C.Phase.REACHED:
            break
    return world, state, trace


def truth(world: Unicycle) -> C.Observation:
    return C.observe(CENTER.inverse() @ world.pose, DEPART)


def test_alpha_beta_follow_eqs_3_1_3_6_3_7() -> None:
    # Robot at (1.5, 0) facing +y: tangential, the centre on its left (+y of base_link).
    obs = C.observe(Pose2D(1.5, 0.0, math.pi / 2), DEPART)
    assert obs.xc == pytest.approx(0.0, abs=1e-12)
    assert obs.yc == pytest.approx(1.5)
    assert obs.alpha == pytest.approx(0.0, abs=1e-12)
    assert obs.beta(inwards=True) == pytest.approx(math.pi / 2)  # turn left to face it
    assert abs(obs.beta(inwards=False)) == pytest.approx(math.pi / 2)
    # Facing the centre: α = +90° (the y axis is a quarter turn off), β_in = 0.
    facing = C.observe(Pose2D(1.5, 0.0, math.pi), DEPART)
    assert facing.beta(inwards=True) == pytest.approx(0.0, abs=1e-12)
    assert abs(facing.beta(inwards=False)) == pytest.approx(math.pi)
    assert facing.alpha == pytest.approx(math.pi / 2)


def test_positive_v_goes_counter_clockwise_that_is_increasing_theta() -> None:
    world, _, trace = run_loop(
        Pose2D(1.5, 0.0, math.pi / 2), C.Target(1.5, math.radians(30), direction=1), seed=1
    )
    thetas = [o.theta for _, o in trace]
    assert thetas[5] > thetas[0]
    assert truth(world).theta == pytest.approx(math.radians(30), abs=math.radians(1.0))


@pytest.mark.parametrize(("seed", "heading_err", "d_err"), [(0, 0.3, 0.0), (1, -0.2, 0.02)])
def test_converges_to_the_circle_and_holds_it(seed: int, heading_err: float, d_err: float) -> None:
    start = Pose2D(1.5 + d_err, 0.0, math.pi / 2 + heading_err)
    # Three quarters of a turn, counter-clockwise.
    _, state, trace = run_loop(start, C.Target(1.5, math.radians(-90), direction=1), seed=seed)
    assert state.phase is C.Phase.REACHED
    circle = [o.d - 1.5 for phase, o in trace if phase is C.Phase.CIRCLE]
    steady = np.array(circle[len(circle) // 4 :])  # after the transient
    assert len(steady) > 200
    assert float(np.sqrt(np.mean(steady**2))) < 0.01
    assert float(np.max(np.abs(steady))) < 0.03


def test_backwards_motion_holds_the_circle_too() -> None:
    world, state, trace = run_loop(
        Pose2D(1.5, 0.0, math.pi / 2), C.Target(1.5, math.radians(-60), direction=-1), seed=3
    )
    assert state.phase is C.Phase.REACHED
    errors = np.array([o.d - 1.5 for phase, o in trace if phase is C.Phase.CIRCLE][50:])
    assert float(np.sqrt(np.mean(errors**2))) < 0.01
    assert truth(world).theta == pytest.approx(math.radians(-60), abs=math.radians(1.0))


@pytest.mark.parametrize(
    ("start", "target_d"),
    [
        (Pose2D(1.5, 0.0, math.pi / 2), 0.8),  # inwards
        (Pose2D(1.5, 0.0, 2.5), 2.3),  # outwards
        (Pose2D(1.0, 0.3, -2.0), 1.6),  # off everything
    ],
)
def test_radius_change_lands_within_tolerance(start: Pose2D, target_d: float) -> None:
    theta0 = C.observe(start, DEPART).theta
    world, state, trace = run_loop(start, C.Target(target_d, theta0), seed=4)
    assert state.phase is C.Phase.REACHED
    assert trace[0][0] is C.Phase.RADIUS
    end = truth(world)
    assert end.d == pytest.approx(target_d, abs=CFG.d_tol)
    assert end.theta == pytest.approx(theta0, abs=math.radians(1.0))


@pytest.mark.parametrize("theta_deg", [-170.0, -45.0, 12.0, 90.0, 179.0])
def test_theta_goals_reached_within_one_degree_facing_the_centre(theta_deg: float) -> None:
    world, state, _ = run_loop(
        Pose2D(1.5, 0.0, math.pi / 2), C.Target(1.2, math.radians(theta_deg)), seed=5
    )
    assert state.phase is C.Phase.REACHED
    end = truth(world)
    assert end.d == pytest.approx(1.2, abs=CFG.d_tol)
    assert math.degrees(abs(C.remaining_angle(end.theta, math.radians(theta_deg), 0))) < 1.0
    # Stopped tangential: the camera (y axis) on the centre, within the tolerance + noise.
    assert abs(math.degrees(end.alpha)) < CFG.orient_tol_deg + 1.0


def test_without_noise_the_loop_is_exact_enough() -> None:
    world, _, trace = run_loop(
        Pose2D(1.5, 0.0, math.pi / 2),
        C.Target(1.5, math.radians(120), direction=1),
        noise=UnicycleNoise.none(),
    )
    errors = [abs(o.d - 1.5) for phase, o in trace if phase is C.Phase.CIRCLE]
    assert max(errors) < 0.005  # the preloaded integral: no transient at the start
    assert truth(world).theta == pytest.approx(math.radians(120), abs=math.radians(0.5))


def test_the_printed_sign_of_eq_3_5_would_diverge() -> None:
    """Documents why the distance term enters with the opposite sign (module docstring)."""
    cfg = CFG

    def printed(obs: C.Observation, integral: float) -> tuple[float, float]:
        eps = 1.5 - obs.d
        integral += eps * DT
        return cfg.p_or * (-obs.alpha) + (cfg.p_dist * eps + cfg.i_dist * integral), integral

    world = Unicycle(Pose2D(1.45, 0.0, math.pi / 2), UnicycleNoise.none())
    integral = 0.0
    for _ in range(300):
        omega, integral = printed(C.observe(world.pose, DEPART), integral)
        world.drive(cfg.speed, max(-cfg.max_omega, min(cfg.max_omega, omega)))
        world.advance(world.t + DT)
    assert abs(truth_of(world) - 1.5) > 0.3


def truth_of(world: Unicycle) -> float:
    return C.observe(world.pose, DEPART).d


def test_anti_windup_bounds_the_integral_term() -> None:
    target = C.Target(1.5, math.pi, direction=1)
    state = C.ControllerState(C.Phase.CIRCLE, target, 0.0, False, 1, rest=math.pi)
    far = C.Observation(1.5 + 2.5 * CFG.d_tol, 0.0, 0.0, 1.5)  # held off the circle
    for _ in range(10_000):
        cmd = C.step(CFG, state, far, DT)
        assert abs(cmd.omega) <= CFG.max_omega
        state = cmd.state
    assert abs(CFG.i_dist * state.integral) <= CFG.i_limit + 1e-9


@given(
    d=st.floats(0.3, 5.0),
    theta=st.floats(-math.pi, math.pi),
    heading=st.floats(-math.pi, math.pi),
    target_d=st.floats(0.3, 5.0),
    target_theta=st.floats(-math.pi, math.pi),
    direction=st.sampled_from([-1, 0, 1]),
)
def test_commands_are_bounded_and_rotation_only_when_misaligned(
    d: float, theta: float, heading: float, target_d: float, target_theta: float, direction: int
) -> None:
    pose = Pose2D(d * math.cos(theta), d * math.sin(theta), heading)
    obs = C.observe(pose, DEPART)
    state = C.start(CFG, C.Target(target_d, target_theta, direction=direction), obs)
    cmd = C.step(CFG, state, obs, DT)
    assert abs(cmd.omega) <= CFG.max_omega
    assert abs(cmd.v) <= max(CFG.speed, CFG.radius_speed)
    if cmd.phase is C.Phase.RADIUS and cmd.v != 0.0:
        assert abs(obs.beta(cmd.state.inwards)) < math.radians(CFG.align_tol_deg)
        assert cmd.v > 0.0  # radius changes drive forward (eq. 3.8's paragraph)


@given(theta=st.floats(-10.0, 10.0), target=st.floats(-10.0, 10.0))
def test_remaining_angle(theta: float, target: float) -> None:
    short = C.remaining_angle(theta, target, 0)
    assert -math.pi < short <= math.pi
    ccw = C.remaining_angle(theta, target, 1)
    cw = C.remaining_angle(theta, target, -1)
    assert 0.0 <= ccw < 2 * math.pi
    assert -2 * math.pi < cw <= 0.0
    for rest in (short, ccw, cw):
        assert math.cos(theta + rest - target) == pytest.approx(1.0, abs=1e-9)


def bearing(world: Unicycle) -> float:
    """Where the robot truly is about the centre, in the centre frame (not depart-relative)."""
    p = CENTER.inverse() @ world.pose
    return math.atan2(p.y, p.x)


def test_a_goal_just_behind_the_robot_counts_as_passed_not_a_lap_ahead() -> None:
    """make demo: lyon's goal at θ = −17.6° came when it stood a little past it, and it
    drove ≈ 235° further round. A goal the robot has just passed is reached."""
    start = Pose2D(1.5 * math.cos(0.55), 1.5 * math.sin(0.55), 0.55 + math.pi / 2)
    world, state, trace = run_loop(start, C.Target(1.5, 0.5, direction=1), seed=6)
    assert state.phase is C.Phase.REACHED
    assert len(trace) < 100  # it orients where it stands
    assert abs(math.degrees(wrap_angle(bearing(world) - 0.55))) < 2.0


def test_a_goal_keeps_its_place_when_the_depart_point_moves_under_it() -> None:
    """The common depart point adopted mid-goal (§3.2.4) shifts every θ; the goal under way
    is the place it named when it started, and the robot stops there, not a lap on."""
    world = Unicycle(CENTER @ Pose2D(1.5, 0.0, math.pi / 2), UnicycleNoise(), seed=7)
    departs = [DEPART, depart_pose(Pose2D(1.5 * math.cos(0.6), 1.5 * math.sin(0.6), 0.0))]

    def obs(depart: Pose2D) -> C.Observation:
        return C.observe(CENTER.inverse() @ world.observed_pose(), depart)

    state = C.start(CFG, C.Target(1.5, math.radians(40), direction=1), obs(departs[0]))
    travelled = 0.0
    last = bearing(world)
    for k in range(3000):
        depart = departs[0] if k < 60 else departs[1]  # adopted: θ drops by 0.6 rad at once
        cmd = C.step(CFG, state, obs(depart), DT)
        state = cmd.state
        world.drive(cmd.v, cmd.omega)
        world.advance(world.t + DT)
        travelled += wrap_angle(bearing(world) - last)
        last = bearing(world)
        if state.phase is C.Phase.REACHED:
            break
    assert state.phase is C.Phase.REACHED
    assert math.degrees(travelled) == pytest.approx(40.0, abs=1.0)
