"""Ray casting and disc clearance against segments, circles and arcs, numba kernels + references.

Segments are rows ``x1, y1, x2, y2, label``, circles ``cx, cy, r, label`` (solid discs, seen
from outside), arcs ``cx, cy, r, start, span, label`` (thin curved walls, seen from either
side: the counter-clockwise angles ``start`` to ``start + span`` radians, span in (0, 2π];
a round room is one arc of span 2π). See :mod:`robotd.sim.scene`. Each compiled kernel has a
plain numpy reference below it, written differently (vectorised over all primitives), which
the tests use to check the kernel.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import FloatArray

_PARALLEL_EPS = 1e-12
_TWO_PI = 2.0 * math.pi
NO_ARCS = np.zeros((0, 6))
"""An empty arc table, for scenes (and tests) without curved walls."""


@njit(cache=True, nogil=True)
def on_arc(arcs: FloatArray, j: int, px: float, py: float) -> bool:
    """Whether the point (px, py), metres, on arc ``j``'s circle lies within the arc's span;
    ``arcs`` float64 ``(A, 6)`` in the module's layout."""
    phi = math.atan2(py - arcs[j, 1], px - arcs[j, 0])
    return bool((phi - arcs[j, 3]) % _TWO_PI <= arcs[j, 4])


@njit(cache=True, nogil=True)
def cast_rays(
    ox: FloatArray,
    oy: FloatArray,
    angle: FloatArray,
    segs: FloatArray,
    circles: FloatArray,
    arcs: FloatArray,
) -> FloatArray:
    """Distance along each ray (origin ``ox, oy``, world angle ``angle``) to the first hit.

    ``ox``, ``oy``, ``angle``: float64 ``(n,)``, metres and radians (counter-clockwise, world
    frame); ``segs`` float64 ``(S, 5)``, ``circles`` ``(C, 4)``, ``arcs`` ``(A, 6)`` in the
    module's layouts (metres, radians). Returns float64 ``(n,)`` metres. ``inf`` where the
    ray hits nothing. A ray starting inside a circle ignores that circle, an arc is hit
    from either side at its nearer crossing within the span, and hits with t <= 0 are
    behind the origin.
    """
    n = ox.shape[0]
    out = np.empty(n)
    for i in range(n):
        dx = math.cos(angle[i])
        dy = math.sin(angle[i])
        best = math.inf
        for j in range(segs.shape[0]):
            ex = segs[j, 2] - segs[j, 0]
            ey = segs[j, 3] - segs[j, 1]
            den = dx * ey - dy * ex
            if abs(den) < _PARALLEL_EPS:
                continue
            wx = segs[j, 0] - ox[i]
            wy = segs[j, 1] - oy[i]
            t = (wx * ey - wy * ex) / den
            u = (wx * dy - wy * dx) / den
            if t > 0.0 and 0.0 <= u <= 1.0 and t < best:
                best = t
        for j in range(circles.shape[0]):
            fx = circles[j, 0] - ox[i]
            fy = circles[j, 1] - oy[i]
            c = fx * fx + fy * fy - circles[j, 2] * circles[j, 2]
            if c <= 0.0:
                continue
            b = fx * dx + fy * dy
            disc = b * b - c
            if disc < 0.0:
                continue
            t = b - math.sqrt(disc)
            if t > 0.0 and t < best:
                best = t
        for j in range(arcs.shape[0]):
            fx = arcs[j, 0] - ox[i]
            fy = arcs[j, 1] - oy[i]
            b = fx * dx + fy * dy
            disc = b * b - (fx * fx + fy * fy - arcs[j, 2] * arcs[j, 2])
            if disc < 0.0:
                continue
            root = math.sqrt(disc)
            for t in (b - root, b + root):
                if 0.0 < t < best and on_arc(arcs, j, ox[i] + t * dx, oy[i] + t * dy):
                    best = t
                    break
        out[i] = best
    return out


def _on_arcs_reference(arcs: FloatArray, px: FloatArray, py: FloatArray) -> npt.NDArray[np.bool_]:
    """Vectorised :func:`on_arc`: points (..., K) against the K arcs (last axis)."""
    phi = np.arctan2(py - arcs[:, 1], px - arcs[:, 0])
    inside: npt.NDArray[np.bool_] = np.mod(phi - arcs[:, 3], _TWO_PI) <= arcs[:, 4]
    return inside


def cast_rays_reference(
    ox: FloatArray,
    oy: FloatArray,
    angle: FloatArray,
    segs: FloatArray,
    circles: FloatArray,
    arcs: FloatArray,
) -> FloatArray:
    """numpy reference of :func:`cast_rays`: all rays against all primitives at once."""
    o = np.stack([ox, oy], axis=1)[:, None, :]
    d = np.stack([np.cos(angle), np.sin(angle)], axis=1)[:, None, :]
    best = np.full(len(ox), np.inf)
    if len(segs):
        p = segs[None, :, 0:2]
        e = segs[None, :, 2:4] - p
        w = p - o

        def cross(a: FloatArray, b: FloatArray) -> FloatArray:
            return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

        den = cross(d, e)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = cross(w, e) / den
            u = cross(w, d) / den
        ok = (np.abs(den) >= _PARALLEL_EPS) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    if len(circles):
        f = circles[None, :, 0:2] - o
        r = circles[None, :, 2]
        c = (f**2).sum(axis=2) - r**2
        b = (f * d).sum(axis=2)
        disc = b**2 - c
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)
        ok = (c > 0) & (disc >= 0) & (t > 0)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    if len(arcs):
        f = arcs[None, :, 0:2] - o
        b = (f * d).sum(axis=2)
        disc = b**2 - ((f**2).sum(axis=2) - arcs[None, :, 2] ** 2)
        with np.errstate(invalid="ignore"):
            root = np.sqrt(disc)
        for t in (b - root, b + root):
            px = o[..., 0] + t * d[..., 0]
            py = o[..., 1] + t * d[..., 1]
            ok = (disc >= 0) & (t > 0) & _on_arcs_reference(arcs, px, py)
            best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    return best


@njit(cache=True, nogil=True)
def disc_clearance(
    x: float, y: float, radius: float, segs: FloatArray, circles: FloatArray, arcs: FloatArray
) -> tuple[float, int, float, float]:
    """Gap between a disc and the nearest primitive: (gap, label, contact x, contact y).

    ``x``, ``y``, ``radius`` in metres; the primitive tables as for :func:`cast_rays`. The
    gap and the contact point are metres, the label the primitive's (its last column).

    The gap is negative when the disc overlaps; the contact point is the nearest point of
    the obstacle (its direction from the disc centre decides the bumper). Label -1 and an
    infinite gap when there is nothing.
    """
    best = math.inf
    label = -1
    cx_best = x
    cy_best = y
    for j in range(segs.shape[0]):
        ax, ay = segs[j, 0], segs[j, 1]
        ex = segs[j, 2] - ax
        ey = segs[j, 3] - ay
        ll = ex * ex + ey * ey
        u = 0.0 if ll == 0.0 else ((x - ax) * ex + (y - ay) * ey) / ll
        u = min(1.0, max(0.0, u))
        px = ax + u * ex
        py = ay + u * ey
        gap = math.hypot(x - px, y - py) - radius
        if gap < best:
            best, label, cx_best, cy_best = gap, int(segs[j, 4]), px, py
    for j in range(circles.shape[0]):
        fx = circles[j, 0] - x
        fy = circles[j, 1] - y
        dist = math.hypot(fx, fy)
        gap = dist - radius - circles[j, 2]
        if gap < best:
            s = 0.0 if dist == 0.0 else (dist - circles[j, 2]) / dist
            best, label = gap, int(circles[j, 3])
            cx_best, cy_best = x + s * fx, y + s * fy
    for j in range(arcs.shape[0]):
        # The nearest point of the arc: on the ray from its centre, else an end point.
        ax, ay, r = arcs[j, 0], arcs[j, 1], arcs[j, 2]
        dist = math.hypot(x - ax, y - ay)
        if dist > 0.0 and on_arc(arcs, j, x, y):
            px, py = ax + r * (x - ax) / dist, ay + r * (y - ay) / dist
        else:
            a0, a1 = arcs[j, 3], arcs[j, 3] + arcs[j, 4]
            px, py = ax + r * math.cos(a0), ay + r * math.sin(a0)
            qx, qy = ax + r * math.cos(a1), ay + r * math.sin(a1)
            if math.hypot(x - qx, y - qy) < math.hypot(x - px, y - py):
                px, py = qx, qy
        gap = math.hypot(x - px, y - py) - radius
        if gap < best:
            best, label, cx_best, cy_best = gap, int(arcs[j, 5]), px, py
    return best, label, cx_best, cy_best


def disc_clearance_reference(
    x: float, y: float, radius: float, segs: FloatArray, circles: FloatArray, arcs: FloatArray
) -> tuple[float, int, float, float]:
    """numpy reference of :func:`disc_clearance`."""
    gaps: list[FloatArray] = []
    labels: list[FloatArray] = []
    points: list[FloatArray] = []
    c = np.array([x, y])
    if len(segs):
        a, e = segs[:, 0:2], segs[:, 2:4] - segs[:, 0:2]
        ll = (e**2).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(ll > 0, ((c - a) * e).sum(axis=1) / ll, 0.0)
        p = a + np.clip(u, 0, 1)[:, None] * e
        gaps.append(np.linalg.norm(c - p, axis=1) - radius)
        labels.append(segs[:, 4])
        points.append(p)
    if len(circles):
        f = circles[:, 0:2] - c
        dist = np.linalg.norm(f, axis=1)
        gaps.append(dist - radius - circles[:, 2])
        labels.append(circles[:, 3])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(dist > 0, (dist - circles[:, 2]) / dist, 0.0)
        points.append(c + s[:, None] * f)
    if len(arcs):
        centres, r = arcs[:, 0:2], arcs[:, 2:3]
        ends = np.stack([arcs[:, 3], arcs[:, 3] + arcs[:, 4]], axis=1)  # (K, 2)
        end_pts = centres[:, None, :] + r[:, :, None] * np.stack(
            [np.cos(ends), np.sin(ends)], axis=2
        )
        nearer_end = np.argmin(np.linalg.norm(end_pts - c, axis=2), axis=1)
        p = end_pts[np.arange(len(arcs)), nearer_end]
        off = c - centres
        dist = np.linalg.norm(off, axis=1)
        radial = (dist > 0) & _on_arcs_reference(arcs, np.full(len(arcs), x), np.full(len(arcs), y))
        with np.errstate(divide="ignore", invalid="ignore"):
            p = np.where(radial[:, None], centres + r * off / dist[:, None], p)
        gaps.append(np.linalg.norm(c - p, axis=1) - radius)
        labels.append(arcs[:, 5])
        points.append(p)
    if not gaps:
        return math.inf, -1, x, y
    g = np.concatenate(gaps)
    k = int(np.argmin(g))
    p = np.concatenate(points)[k]
    return float(g[k]), int(np.concatenate(labels)[k]), float(p[0]), float(p[1])
