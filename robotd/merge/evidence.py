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

    Box counts by running sums along rows, then along columns: O(cells) for any r.
    """
    h, w = codes.shape
    occ_rows = np.zeros((h, w), np.int32)
    free_rows = np.zeros((h, w), np.int32)
    for i in range(h):
        no = 0
        nf = 0
        for j in range(min(r, w)):
            no += codes[i, j] == OCC
            nf += codes[i, j] == FREE
        for j in range(w):
            if j + r < w:
                no += codes[i, j + r] == OCC
                nf += codes[i, j + r] == FREE
            if j - r - 1 >= 0:
                no -= codes[i, j - r - 1] == OCC
                nf -= codes[i, j - r - 1] == FREE
            occ_rows[i, j] = no
            free_rows[i, j] = nf
    full = (2 * r + 1) ** 2
    out = np.zeros((h, w), np.uint8)
    for j in range(w):
        no = 0
        nf = 0
        for i in range(min(r, h)):
            no += occ_rows[i, j]
            nf += free_rows[i, j]
        for i in range(h):
            if i + r < h:
                no += occ_rows[i + r, j]
                nf += free_rows[i + r, j]
            if i - r - 1 >= 0:
                no -= occ_rows[i - r - 1, j]
                nf -= free_rows[i - r - 1, j]
            out[i, j] = (NEAR if no > 0 else 0) | (CLEAR if nf == full else 0)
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
    pts: Points, marks: UInt8Array, cx: float, cy: float, inv_res: float
) -> BoolArray:
    """Occupied cells (centre-relative ``pts``) whose mirror about the centre is CLEAR."""
    out = np.zeros(pts.shape[0], np.bool_)
    for k in range(pts.shape[0]):
        out[k] = _mark_at(marks, cx, cy, inv_res, -pts[k, 0], -pts[k, 1]) & CLEAR != 0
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
) -> tuple[int, int]:
    """Margin of θ over θ + π from both maps' symmetry-breaking cells, and votes cast.

    B's cells go into A by p = R(θ) q + t, A's into B by the inverse q = R(-θ) p - R(-θ) t.
    Under θ + π the first become -p + 2t, the second exactly -q.
    """
    itx = -(c * tx + s * ty)
    ity = -(-s * tx + c * ty)
    ma, na = _votes(pa, marks_b, cb_x, cb_y, inv_res_b, c, -s, itx, ity, 0.0, 0.0)
    mb, nb = _votes(pb, marks_a, ca_x, ca_y, inv_res_a, c, s, tx, ty, 2.0 * tx, 2.0 * ty)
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
        marks = tolerance_marks(m.codes, r_vote)
        cx, cy = m.center_cells()
        inv = 1.0 / m.resolution
        mirror = tolerance_marks(m.codes, r_mirror) if r_mirror != r_vote else marks
        mask = breaking_mask(occ, mirror, cx, cy, inv)
        return cls(marks, np.ascontiguousarray(occ[mask]), cx, cy, inv)


def flip_margin(
    a: Evidence, b: Evidence, theta: float, t: tuple[float, float] = (0.0, 0.0)
) -> tuple[int, int]:
    """(margin, votes) of θ over θ + 180° for B rotated into A."""
    return flip_margin_kernel(
        a.breaking, a.marks, a.cx, a.cy, a.inv_res, b.breaking, b.marks, b.cx, b.cy, b.inv_res,
        math.cos(theta), math.sin(theta), t[0], t[1],
    )  # fmt: skip


def flip_margin_py(
    a: GridMap,
    b: GridMap,
    theta: float,
    t: tuple[float, float],
    r_vote: int,
    r_mirror: int,
) -> tuple[int, int]:
    """Plain-Python reference of :func:`flip_margin`, written from the definitions: both
    hypotheses θ and θ + π applied explicitly to every symmetry-breaking cell."""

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
            for th in (theta, theta + math.pi):
                c, s = math.cos(th), math.sin(th)
                if inverse:  # A's cell into B: q = R(-θ)(p - t)
                    x, y = x0 - t[0], y0 - t[1]
                    q = (c * x + s * y, -s * x + c * y)
                else:  # B's cell into A: p = R(θ) q + t
                    q = (c * x0 - s * y0 + t[0], s * x0 + c * y0 + t[1])
                votes.append(vote(mark(dst, other, *q)))
            margin += votes[0] - votes[1]
            cast += votes[0] != 0 or votes[1] != 0
    return margin, cast
