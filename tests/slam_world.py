"""A small simulated world for the SLAM tests: a room of wall segments, a ray caster and a
looped path with systematically biased, noisy odometry."""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# An 8 m x 6 m room with a pillar and wall stubs, so that no pose looks like another.
ROOM: FloatArray = np.array(
    [
        [0.0, 0.0, 8.0, 0.0],
        [8.0, 0.0, 8.0, 6.0],
        [8.0, 6.0, 0.0, 6.0],
        [0.0, 6.0, 0.0, 0.0],
        [3.0, 2.5, 4.5, 2.5],
        [4.5, 2.5, 4.5, 3.5],
        [4.5, 3.5, 3.0, 3.5],
        [3.0, 3.5, 3.0, 2.5],
        [8.0, 2.0, 7.2, 2.0],
        [0.0, 4.5, 0.6, 4.2],
        [5.5, 6.0, 5.5, 5.4],
        [1.5, 0.0, 1.5, 0.5],
    ]
)


def cast(pose: FloatArray, angles: FloatArray, walls: FloatArray = ROOM) -> FloatArray:
    """Ranges from ``pose`` along ``angles`` (robot frame) to the nearest wall, 0 if none."""
    phi = pose[2] + angles
    dx, dy = np.cos(phi)[:, None], np.sin(phi)[:, None]
    ax, ay, bx, by = (walls[:, i][None, :] for i in range(4))
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((ax - pose[0]) * ey - (ay - pose[1]) * ex) / den
        s = ((ax - pose[0]) * dy - (ay - pose[1]) * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
    t = np.where(hit, t, np.inf)
    r = t.min(axis=1)
    return np.where(np.isfinite(r), r, 0.0)


def loop_path(steps: int = 64) -> FloatArray:
    """Poses around the pillar: a rounded rectangle, heading along the path."""
    out = []
    for k in range(steps):
        a = 2.0 * math.pi * k / steps
        x = 4.0 + 2.6 * math.cos(a)
        y = 3.0 + 1.9 * math.sin(a)
        out.append((x, y, a + math.pi / 2.0))
    return np.array(out)


def relative(a: FloatArray, b: FloatArray) -> FloatArray:
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], _wrap(b[2] - a[2])])


def compose(a: FloatArray, d: FloatArray) -> FloatArray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1], _wrap(a[2] + d[2])])


def _wrap(t: float) -> float:
    return (t + math.pi) % (2.0 * math.pi) - math.pi


def noisy_odometry(truth: FloatArray, seed: int) -> FloatArray:
    """Odometry with a 4 % rotation scale error, 3 % distance error and per-step noise."""
    rng = np.random.default_rng(seed)
    odom = [truth[0].copy()]
    for a, b in itertools.pairwise(truth):
        d = relative(a, b)
        dist = math.hypot(d[0], d[1])
        d[:2] *= 1.03
        d[2] = d[2] * 1.04 + 0.02 * dist
        d += rng.normal(0.0, [0.01, 0.01, 0.005])
        odom.append(compose(odom[-1], d))
    return np.array(odom)


def scan_angles(beams: int = 180) -> FloatArray:
    return np.linspace(-math.pi, math.pi, beams, endpoint=False)


def loop_error(path: FloatArray, truth: FloatArray) -> float:
    """Error of the relative pose between first and last pose against the truth's."""
    e = relative(path[0], path[-1]) - relative(truth[0], truth[-1])
    return float(math.hypot(e[0], e[1]))
