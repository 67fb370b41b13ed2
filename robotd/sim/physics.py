"""Differential-drive physics of the simulated Kobuki bases (numba kernels).

Each robot's state is a row of ``STATE_FIELDS`` floats. One fixed step (``dt``) does, per
robot in index order:

1. the wheel speeds approach their targets within the body's acceleration limits;
2. the ground moves as the wheels would, scaled by a per-wheel slip factor (drawn once per
   robot) and a small per-step slip noise, integrated along the arc (midpoint heading);
3. a move that would make the robot's disc overlap a solid primitive or another robot's
   disc is cut short by bisection at the contact point and the wheels stall: the robot stops
   without penetrating (a move that opens an existing overlap is allowed);
4. the encoders count the wheels' own rotation (they do not see slip), the gyro integrates
   the true yaw rate with a scale error, white noise and a bias doing a random walk;
5. a contact within ``contact_m`` of the front half presses the bumper of its sector.

The kernels take noise pre-drawn by the caller, so a run is a pure function of the seed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robotd.arrays import FloatArray
from robotd.sim.raycast import disc_clearance

# State fields (columns of the (n_robots, STATE_FIELDS) state array).
X, Y, TH = 0, 1, 2
VL, VR = 3, 4  # actual wheel surface speeds, m/s
TL, TR = 5, 6  # target wheel speeds from Base Control, m/s
EL, ER = 7, 8  # cumulative wheel travel seen by the encoders, m
GH, GR, GB = 9, 10, 11  # gyro heading (unwrapped), gyro rate, gyro bias
BUMP, HIT = 12, 13  # bumper bits, label id of the touched obstacle (-1 none)
STATE_FIELDS = 14

# Per-robot parameters (columns of the (n_robots, PARAM_FIELDS) array).
SLIP_L, SLIP_R, GYRO_SCALE = 0, 1, 2
PARAM_FIELDS = 3

# Shared constants (entries of the CONST_FIELDS vector).
C_BASE, C_RADIUS, C_ACC_LIN, C_ACC_ANG = 0, 1, 2, 3
C_SLIP_NOISE, C_GYRO_NOISE, C_GYRO_RW, C_DT, C_CONTACT = 4, 5, 6, 7, 8
CONST_FIELDS = 9

NOISE_FIELDS = 4  # per robot and step: slip left, slip right, gyro white, gyro bias walk

BUMPER_RIGHT, BUMPER_CENTRE, BUMPER_LEFT = 1, 2, 4
"""Kobuki BumperBits (protocols.md §2)."""
_CENTRE_HALF_WIDTH = math.radians(30.0)
_BISECTIONS = 12


@njit(cache=True, nogil=True)
def approach_wheels(
    vl: float,
    vr: float,
    tl: float,
    tr: float,
    base: float,
    acc_lin: float,
    acc_ang: float,
    h: float,
) -> tuple[float, float]:
    """Wheel speeds after ``h`` seconds of accelerating towards the targets (body limits)."""
    v = 0.5 * (vl + vr)
    w = (vr - vl) / base
    dv = 0.5 * (tl + tr) - v
    dw = (tr - tl) / base - w
    v += min(acc_lin * h, max(-acc_lin * h, dv))
    w += min(acc_ang * h, max(-acc_ang * h, dw))
    return v - 0.5 * w * base, v + 0.5 * w * base


@njit(cache=True, nogil=True)
def bumper_bits(x: float, y: float, th: float, px: float, py: float) -> int:
    """Which bumper a contact at point (px, py) presses: none behind the robot."""
    bearing = math.atan2(py - y, px - x) - th
    bearing = (bearing + math.pi) % (2.0 * math.pi) - math.pi
    if abs(bearing) > 0.5 * math.pi:
        return 0
    if bearing > _CENTRE_HALF_WIDTH:
        return BUMPER_LEFT
    if bearing < -_CENTRE_HALF_WIDTH:
        return BUMPER_RIGHT
    return BUMPER_CENTRE


@njit(cache=True, nogil=True)
def robot_clearance(
    i: int,
    x: float,
    y: float,
    state: FloatArray,
    consts: FloatArray,
    segs: FloatArray,
    circles: FloatArray,
    arcs: FloatArray,
    robot_label0: int,
) -> tuple[float, int, float, float]:
    """Gap of robot ``i``'s disc at (x, y) to the scene and to the other robots' discs."""
    radius = consts[C_RADIUS]
    gap, label, px, py = disc_clearance(x, y, radius, segs, circles, arcs)
    for j in range(state.shape[0]):
        if j == i:
            continue
        fx = state[j, X] - x
        fy = state[j, Y] - y
        dist = math.hypot(fx, fy)
        g = dist - 2.0 * radius
        if g < gap:
            s = 0.5 if dist == 0.0 else radius / dist
            gap, label, px, py = g, robot_label0 + j, x + s * fx, y + s * fy
    return gap, label, px, py


@njit(cache=True, nogil=True)
def step_robot(
    i: int,
    state: FloatArray,
    params: FloatArray,
    consts: FloatArray,
    noise: FloatArray,
    segs: FloatArray,
    circles: FloatArray,
    arcs: FloatArray,
    robot_label0: int,
) -> None:
    """Advance robot ``i`` by one step ``consts[C_DT]`` in place (module docstring)."""
    dt = consts[C_DT]
    base = consts[C_BASE]
    s = state[i]
    vl, vr = approach_wheels(
        s[VL], s[VR], s[TL], s[TR], base, consts[C_ACC_LIN], consts[C_ACC_ANG], dt
    )
    gl = vl * params[i, SLIP_L] * (1.0 + consts[C_SLIP_NOISE] * noise[0])
    gr = vr * params[i, SLIP_R] * (1.0 + consts[C_SLIP_NOISE] * noise[1])
    ds = 0.5 * (gl + gr) * dt
    dth = (gr - gl) / base * dt
    mid = s[TH] + 0.5 * dth
    mx = ds * math.cos(mid)
    my = ds * math.sin(mid)
    frac = 1.0
    if ds != 0.0:
        gap0 = robot_clearance(i, s[X], s[Y], state, consts, segs, circles, arcs, robot_label0)[0]
        gap1 = robot_clearance(
            i, s[X] + mx, s[Y] + my, state, consts, segs, circles, arcs, robot_label0
        )[0]
        if gap1 < 0.0 and gap1 < gap0:
            lo, hi = 0.0, 1.0
            if gap0 >= 0.0:
                for _ in range(_BISECTIONS):
                    m = 0.5 * (lo + hi)
                    g = robot_clearance(
                        i,
                        s[X] + m * mx,
                        s[Y] + m * my,
                        state,
                        consts,
                        segs,
                        circles,
                        arcs,
                        robot_label0,
                    )[0]
                    if g < 0.0:
                        hi = m
                    else:
                        lo = m
            frac = lo
    s[X] += frac * mx
    s[Y] += frac * my
    s[TH] += frac * dth
    s[EL] += frac * vl * dt
    s[ER] += frac * vr * dt
    if frac < 1.0:
        vl = 0.0
        vr = 0.0
    s[VL] = vl
    s[VR] = vr
    rate = frac * dth / dt
    s[GR] = rate * params[i, GYRO_SCALE] + s[GB] + consts[C_GYRO_NOISE] * noise[2]
    s[GH] += s[GR] * dt
    s[GB] += consts[C_GYRO_RW] * math.sqrt(dt) * noise[3]
    gap, label, px, py = robot_clearance(
        i, s[X], s[Y], state, consts, segs, circles, arcs, robot_label0
    )
    if gap < consts[C_CONTACT]:
        s[HIT] = label
        s[BUMP] = bumper_bits(s[X], s[Y], s[TH], px, py)
    else:
        s[HIT] = -1.0
        s[BUMP] = 0.0


@njit(cache=True, nogil=True)
def advance(
    state: FloatArray,
    params: FloatArray,
    consts: FloatArray,
    noise: FloatArray,
    segs: FloatArray,
    circles: FloatArray,
    arcs: FloatArray,
    robot_label0: int,
    hist: FloatArray,
    k0: int,
) -> None:
    """Run ``noise.shape[0]`` steps from step ``k0``; store each new state in the ring ``hist``.

    ``hist[(k0 + m + 1) % len(hist)]`` receives the state after step ``k0 + m + 1``.
    """
    length = hist.shape[0]
    for m in range(noise.shape[0]):
        for i in range(state.shape[0]):
            step_robot(i, state, params, consts, noise[m, i], segs, circles, arcs, robot_label0)
        hist[(k0 + m + 1) % length, :, :] = state


@njit(cache=True, nogil=True)
def predict_track(
    row: FloatArray, slip_l: float, slip_r: float, consts: FloatArray, times: FloatArray
) -> FloatArray:
    """Noise-free poses (len(times), 3) of one robot ``times`` seconds ahead of state ``row``.

    The lidar needs poses through a revolution that has not happened yet (§ world.py); this
    integrates the same drive model with the current targets, ignoring collisions.
    """
    base = consts[C_BASE]
    x, y, th, vl, vr = row[X], row[Y], row[TH], row[VL], row[VR]
    out = np.empty((times.shape[0], 3))
    now = 0.0
    for k in range(times.shape[0]):
        while now < times[k]:
            h = min(consts[C_DT], times[k] - now)
            vl, vr = approach_wheels(
                vl, vr, row[TL], row[TR], base, consts[C_ACC_LIN], consts[C_ACC_ANG], h
            )
            gl = vl * slip_l
            gr = vr * slip_r
            ds = 0.5 * (gl + gr) * h
            dth = (gr - gl) / base * h
            x += ds * math.cos(th + 0.5 * dth)
            y += ds * math.sin(th + 0.5 * dth)
            th += dth
            now += h
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = th
    return out
