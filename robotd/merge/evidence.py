"""Symmetry-breaking evidence: does a hypothesis beat its own 180° flip? (§3.3.3)

In a scene symmetric about the centre (the two-pillar room) θ and θ + 180° explain the
walls and pillars equally well, and the flip often scores *higher* on ω̃ because it brings
the two robots' viewpoints closer together. Only cells that break the symmetry can decide.
A map's own evidence tells which those are: an occupied cell whose mirror image about the
centre the same map saw as free (with a tolerance of a few cells for centre error) is
part of an asymmetric object. For each such cell of either map we look at the other map
under θ and under θ + 180° (the mirror point) and vote: occupied nearby supports, free all
around contradicts. The margin (support - contradiction) under θ minus that under the flip
is counted in cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.merge.grid import FREE, OCC, GridMap

FloatArray = npt.NDArray[np.float64]
Points = npt.NDArray[np.floating[Any]]
"""Centre-relative points, metres (float32 or float64)."""
BoolArray = npt.NDArray[np.bool_]
UInt8Array = npt.NDArray[np.uint8]

NEAR, CLEAR = 1, 2
"""Bits of :attr:`Evidence.marks`: occupied within the tolerance; free all around."""


def window_count(mask: BoolArray, r: int) -> npt.NDArray[np.int64]:
    """Number of True cells in the (2r+1)² window about each cell (zero padding);
    the reference of :func:`tolerance_marks`."""
    padded = np.pad(mask.astype(np.int64), r + 1)
    s = padded.cumsum(0).cumsum(1)
    k = 2 * r + 1
    h, w = mask.shape
    out = s[k : k + h, k : k + w] - s[0:h, k : k + w] - s[k : k + h, 0:w] + s[0:h, 0:w]
    return np.asarray(out, np.int64)


def tolerance_marks_py(codes: UInt8Array, r: int) -> UInt8Array:
    """Reference of :func:`tolerance_marks` with numpy box sums."""
    k = (2 * r + 1) ** 2
    near = window_count(codes == OCC, r) > 0
    clear = window_count(codes == FREE, r) == k
    return np.asarray(near * NEAR + clear * CLEAR, np.uint8)


@njit(cache=True, nogil=True)
def tolerance_marks(codes: UInt8Array, r: int) -> UInt8Array:
    """NEAR where an occupied cell lies within r cells (Chebyshev), CLEAR where all the
    (2r+1)² cells about it are free (outside the map counts as not free).

    A dilation of the occupied cells and an erosion of the free ones, separable: OR and
    AND over the row window, then over the column window. Each pass runs along whole
    rows of bytes, which the compiler vectorises; r is a few cells, so the (2r+1)
    passes per row cost less than running counts would.
    """
    h, w = codes.shape
    k = 2 * r + 1
    # NEAR bit: occupied, CLEAR bit: free (the codes' two bits swapped); padding neither
    cells = np.zeros((h + 2 * r, w + 2 * r), np.uint8)
    for i in range(h):
        for j in range(w):
            v = codes[i, j]
            cells[i + r, j + r] = (v >> 1) | ((v & 1) << 1)
    rows = np.empty((h + 2 * r, w), np.uint8)
    near = np.empty(w, np.uint8)
    clear = np.empty(w, np.uint8)
    for i in range(h + 2 * r):
        near[:] = 0
        clear[:] = CLEAR
        for d in range(k):
            for j in range(w):
                near[j] |= cells[i, j + d]
                clear[j] &= cells[i, j + d]
        for j in range(w):
            rows[i, j] = (near[j] & NEAR) | clear[j]
    out = np.empty((h, w), np.uint8)
    for i in range(h):
        near[:] = 0
        clear[:] = CLEAR
        for d in range(k):
            for j in range(w):
                near[j] |= rows[i + d, j]
                clear[j] &= rows[i + d, j]
        for j in range(w):
            out[i, j] = (near[j] & NEAR) | clear[j]
    return out


@njit(cache=True, nogil=True)
def _mark_at(marks: UInt8Array, cx: float, cy: float, inv_res: float, x: float, y: float) -> int:
    col = math.floor(cx + x * inv_res)
    row = math.floor(cy + y * inv_res)
    if row < 0 or col < 0 or row >= marks.shape[0] or col >= marks.shape[1]:
        return 0
    return int(marks[row, col])


@njit(cache=True, nogil=True)
def breaking_mask(
    pts: Points, codes: UInt8Array, cx: float, cy: float, inv_res: float, r: int
) -> BoolArray:
    """Occupied cells (centre-relative ``pts``) whose mirror about the centre is CLEAR at
    tolerance r: every cell of the (2r+1)² window about the mirror point free (outside the
    map is not free). Looked up at the few mirror points rather than marked map-wide."""
    h, w = codes.shape
    out = np.zeros(pts.shape[0], np.bool_)
    for k in range(pts.shape[0]):
        col = math.floor(cx - pts[k, 0] * inv_res)
        row = math.floor(cy - pts[k, 1] * inv_res)
        if row < r or col < r or row + r >= h or col + r >= w:
            continue
        clear = True
        for i in range(row - r, row + r + 1):
            for j in range(col - r, col + r + 1):
                if codes[i, j] != FREE:
                    clear = False
                    break
            if not clear:
                break
        out[k] = clear
    return out


@njit(cache=True, nogil=True)
def _votes(
    pts: FloatArray,
    marks: UInt8Array,
    cx: float,
    cy: float,
    inv_res: float,
    c: float,
    s: float,
    tx: float,
    ty: float,
    mx: float,
    my: float,
) -> tuple[int, int]:
    """Σ vote(θ) - vote(θ+π) over ``pts`` rotated by (c, s), shifted by t; and the votes cast.

    The point under the flipped hypothesis is the mirror -p of the point p plus (mx, my).
    """
    margin = 0
    cast = 0
    for k in range(pts.shape[0]):
        x = c * pts[k, 0] - s * pts[k, 1] + tx
        y = s * pts[k, 0] + c * pts[k, 1] + ty
        m0 = _mark_at(marks, cx, cy, inv_res, x, y)
        m1 = _mark_at(marks, cx, cy, inv_res, mx - x, my - y)
        v0 = (1 if m0 & NEAR else 0) - (1 if m0 & CLEAR else 0)
        v1 = (1 if m1 & NEAR else 0) - (1 if m1 & CLEAR else 0)
        margin += v0 - v1
        if v0 != 0 or v1 != 0:
            cast += 1
    return margin, cast


@njit(cache=True, nogil=True)
def flip_margin_kernel(
    pa: FloatArray,
    marks_a: UInt8Array,
    ca_x: float,
    ca_y: float,
    inv_res_a: float,
    pb: FloatArray,
    marks_b: UInt8Array,
    cb_x: float,
    cb_y: float,
    inv_res_b: float,
    c: float,
    s: float,
    tx: float,
    ty: float,
    fx: float,
    fy: float,
) -> tuple[int, int]:
    """Margin of (θ, t) over (θ + π, f) from both maps' symmetry-breaking cells, and votes cast.

    B's cells go into A by p = R(θ) q + t, A's into B by the inverse q = R(-θ)(p - t).
    Under (θ + π, f) the first become -p + t + f, the second -q - R(-θ)(t - f).
    """
    itx = -(c * tx + s * ty)
    ity = -(-s * tx + c * ty)
    dx, dy = tx - fx, ty - fy
    amx = -(c * dx + s * dy)
    amy = -(-s * dx + c * dy)
    ma, na = _votes(pa, marks_b, cb_x, cb_y, inv_res_b, c, -s, itx, ity, amx, amy)
    mb, nb = _votes(pb, marks_a, ca_x, ca_y, inv_res_a, c, s, tx, ty, tx + fx, ty + fy)
    return ma + mb, na + nb


@dataclass(frozen=True, eq=False)
class Evidence:
    """A map's tolerance marks and its symmetry-breaking occupied cells.

    ``r_vote`` is the tolerance (cells) of a vote; ``r_mirror`` that of the mirror test,
    larger because a centre error e moves a wall's mirror image by 2e.
    """

    marks: UInt8Array
    breaking: FloatArray
    cx: float
    cy: float
    inv_res: float

    @classmethod
    def of(cls, m: GridMap, occ: Points, r_vote: int, r_mirror: int) -> Evidence:
        cx, cy = m.center_cells()
        inv = 1.0 / m.resolution
        mask = breaking_mask(occ, m.codes, cx, cy, inv, r_mirror)
        return cls(tolerance_marks(m.codes, r_vote), np.ascontiguousarray(occ[mask]), cx, cy, inv)


def flip_margin(
    a: Evidence,
    b: Evidence,
    theta: float,
    t: tuple[float, float] = (0.0, 0.0),
    t_flip: tuple[float, float] | None = None,
) -> tuple[int, int]:
    """(margin, votes) of θ shifted by t over θ + 180° shifted by ``t_flip`` (default t) for
    B rotated into A.

    Each hypothesis should be judged at its own best shift: with the centres off by a few
    centimetres, a symmetric scene's flip explains the maps as well as the truth, but only
    at another shift, and judged at the truth's shift it would lose for no reason. With
    each at its own, the margin of θ is minus the margin of θ + 180°.
    """
    f = t if t_flip is None else t_flip
    return flip_margin_kernel(
        a.breaking, a.marks, a.cx, a.cy, a.inv_res, b.breaking, b.marks, b.cx, b.cy, b.inv_res,
        math.cos(theta), math.sin(theta), t[0], t[1], f[0], f[1],
    )  # fmt: skip


def flip_margin_py(
    a: GridMap,
    b: GridMap,
    theta: float,
    t: tuple[float, float],
    t_flip: tuple[float, float],
    r_vote: int,
    r_mirror: int,
) -> tuple[int, int]:
    """Plain-Python reference of :func:`flip_margin`, written from the definitions: both
    hypotheses (θ, t) and (θ + π, t_flip) applied explicitly to every symmetry-breaking cell."""

    def mark(m: GridMap, marks: UInt8Array, x: float, y: float) -> int:
        cx, cy = m.center_cells()
        col, row = math.floor(cx + x / m.resolution), math.floor(cy + y / m.resolution)
        if 0 <= row < m.height and 0 <= col < m.width:
            return int(marks[row, col])
        return 0

    def vote(v: int) -> int:
        return (1 if v & NEAR else 0) - (1 if v & CLEAR else 0)

    margin = cast = 0
    for src, dst, inverse in ((a, b, True), (b, a, False)):
        own_mirror = tolerance_marks_py(src.codes, r_mirror)
        other = tolerance_marks_py(dst.codes, r_vote)
        for x0, y0 in src.occupied_offsets().tolist():
            if not mark(src, own_mirror, -x0, -y0) & CLEAR:
                continue
            votes = []
            for th, sh in ((theta, t), (theta + math.pi, t_flip)):
                c, s = math.cos(th), math.sin(th)
                if inverse:  # A's cell into B: q = R(-θ)(p - t)
                    x, y = x0 - sh[0], y0 - sh[1]
                    q = (c * x + s * y, -s * x + c * y)
                else:  # B's cell into A: p = R(θ) q + t
                    q = (c * x0 - s * y0 + sh[0], s * x0 + c * y0 + sh[1])
                votes.append(vote(mark(dst, other, *q)))
            margin += votes[0] - votes[1]
            cast += votes[0] != 0 or votes[1] != 0
    return margin, cast
