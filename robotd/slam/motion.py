"""gmapping's odometry motion model with srr / srt / str / stt: p(x_t | x_t-1, u) of eq. 2.12.

The odometry increment u = (dx, dy, dtheta) is taken in the frame of the previous odometry
pose. Its noise is Gaussian and independent per axis, with standard deviations that grow
with the motion (gmapping's ``MotionModel::drawFromMotion``):

    sigma_x     = srr |dx| + str |dtheta| + 0.3 srr |dy|
    sigma_y     = srr |dy| + str |dtheta| + 0.3 srr |dx|
    sigma_theta = stt |dtheta| + srt sqrt(dx^2 + dy^2)

``motion_log_density`` evaluates that Gaussian at a candidate pose (the EKF-like Gaussian
approximation the report mentions for eqs. 2.14-2.16); ``sample_motion`` draws from it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robotd.arrays import FloatArray

MIN_SIGMA = (1e-3, 1e-3, 1e-3)
"""Floor of the motion stds (m, m, rad): a robot at rest still has a proper density."""


def motion_sigmas(
    odom_delta: FloatArray, srr: float, srt: float, str_: float, stt: float
) -> FloatArray:
    """Standard deviations (x, y, theta) of the increment's noise, floored at MIN_SIGMA."""
    dx, dy, dt = (abs(float(v)) for v in odom_delta)
    sxy = 0.3 * srr
    sig = np.array(
        [
            srr * dx + str_ * dt + sxy * dy,
            srr * dy + str_ * dt + sxy * dx,
            stt * dt + srt * math.hypot(dx, dy),
        ]
    )
    return np.asarray(np.maximum(sig, MIN_SIGMA), dtype=np.float64)


def gyro_heading_sigma(dtheta: float, dt: float, gyro_stt: float, gyro_drift: float) -> float:
    """Standard deviation of a heading increment the gyro measured (the Kobuki driver's
    odometry heading, ``devices.base.use_gyro_heading``): its scale error times the turn
    plus its drift over the interval. Wheel slip, the bulk of ``stt``/``srt``, does not
    enter a gyro's heading, so the scan matcher need not be trusted over it."""
    return max(gyro_stt * abs(dtheta) + gyro_drift * abs(dt), MIN_SIGMA[2])


@njit(cache=True, nogil=True)
def relative(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a^-1 * b``: pose b in the frame of pose a, angle wrapped to [-pi, pi).

    Poses here are float64 ``(3,)`` arrays (x, y metres, θ radians); so is the result."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2])])


@njit(cache=True, nogil=True)
def compose(a: FloatArray, d: FloatArray) -> FloatArray:
    """``a * d``: the increment d (in a's frame) applied to pose a; float64 ``(3,)`` each
    (metres, radians), the angle wrapped to [-pi, pi)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1], wrap(a[2] + d[2])])


@njit(cache=True, nogil=True, inline="always")
def wrap(t: float) -> float:
    """:func:`robotd.frames.wrap_angle` for numba kernels (rad, to [-pi, pi))."""
    return (t + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, nogil=True)
def sample_motion(
    prev: FloatArray, odom_delta: FloatArray, sigma: FloatArray, normals: FloatArray
) -> FloatArray:
    """``prev * (u + sigma * normals)``: one draw from the motion model. ``prev``, the
    increment ``odom_delta`` (u, in ``prev``'s frame) and its standard deviations ``sigma``
    (metres, radians), ``normals`` (standard normal draws): float64 ``(3,)``; so is the
    result."""
    return compose(prev, odom_delta + sigma * normals)


@njit(cache=True, nogil=True)
def motion_log_density(
    prev: FloatArray, odom_delta: FloatArray, sigma: FloatArray, pose: FloatArray
) -> float:
    """log p(pose | prev, u) up to a constant shared by all particles of one step: the
    arguments as for :func:`sample_motion`, ``pose`` float64 ``(3,)`` (metres, radians)."""
    c, s = math.cos(prev[2]), math.sin(prev[2])
    dx, dy = pose[0] - prev[0], pose[1] - prev[1]
    ex = c * dx + s * dy - odom_delta[0]
    ey = -s * dx + c * dy - odom_delta[1]
    et = pose[2] - prev[2] - odom_delta[2]
    et = (et + math.pi) % (2.0 * math.pi) - math.pi
    return float(-0.5 * ((ex / sigma[0]) ** 2 + (ey / sigma[1]) ** 2 + (et / sigma[2]) ** 2))


def motion_log_density_reference(
    prev: FloatArray, odom_delta: FloatArray, sigma: FloatArray, pose: FloatArray
) -> float:
    """Plain-Python :func:`motion_log_density`."""
    e = relative(prev, pose) - odom_delta
    e[2] = wrap(float(e[2]))
    return float(-0.5 * np.sum((e / sigma) ** 2))
