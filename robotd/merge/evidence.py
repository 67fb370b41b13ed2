"""Symmetry-breaking evidence: does a hypothesis beat its symmetric rivals? (§3.3.3)

In a scene symmetric about the centre (the two-pillar room, a square room with four
pillars, ...) θ and θ + φ explain the walls and pillars equally well for every symmetry
angle φ, and a rival often scores *higher* on ω̃ because it brings the two robots'
viewpoints closer together. Only cells that break the symmetry can decide.

Which symmetries a scene has is read off the maps: an occupied cell whose image under a
rotation by φ about the centre lands near an occupied cell of the same map (within a
tolerance of a few cells for the centre error) is symmetric under φ, one whose image the
map saw as free all around breaks it. The rotations under which most cells are symmetric
(:func:`symmetry_order`) make the scene's cyclic group; 180° is always in it.

A map's breaking cells for φ then vote between a hypothesis and its rival θ + φ: each is
looked up in the other map under both, occupied nearby supports, free all around
contradicts. The margin (support - contradiction) under θ minus that under the rival is
counted in cells, each hypothesis at its own best shift.

The robots themselves are in the maps: each robot's lidar sees the others on the circle,
and in a symmetric room they are the one thing that is not symmetric. They are not evidence:
a robot's map shows its peers where they were and its own place free, the same view from
every robot, so the rotation that lays one robot's place on another's explains the robots
best, whatever the truth. Occupied cells in the *robot band* (the distances from the
centre at which any robot has been, widened by a body: :func:`widen_band`) break no
symmetry; static objects elsewhere still do.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robotd.arrays import BoolArray, FloatArray, Int64Array, Points, UInt8Array
from robotd.merge.grid import FREE, OCC, GridMap

NEAR, CLEAR = 1, 2
"""Bits of :attr:`Evidence.marks`: occupied within the tolerance; free all around."""

Band = tuple[float, float]
"""Distances from the centre (metres, least and greatest) at which robots have been seen."""
ROBOT_BODY_M = 0.3
"""How far from a robot's centre another robot's lidar sees it in a map: the Kobuki's
body (0.18 m) and SLAM's pose error of the robot that saw it."""


def widen_band(band: Band | None, distance: float, body: float = ROBOT_BODY_M) -> Band:
    """The robot band that also holds a robot ``distance`` from the centre."""
    lo, hi = max(distance - body, 0.0), distance + body
    return (lo, hi) if band is None else (min(band[0], lo), max(band[1], hi))


def outside_band(pts: Points, band: Band | None) -> BoolArray:
    """Which centre-relative points lie outside the robot band (all without one)."""
    if band is None:
        return np.ones(len(pts), np.bool_)
    r = np.hypot(pts[:, 0], pts[:, 1])
    return np.asarray((r < band[0]) | (r > band[1]), np.bool_)


def window_count(mask: BoolArray, r: int) -> Int64Array:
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
def rotation_images(
    pts: Points,
    codes: UInt8Array,
    cx: float,
    cy: float,
    inv_res: float,
    r: int,
    c: float,
    s: float,
    stride: int,
    near_too: bool,
) -> UInt8Array:
    """NEAR or CLEAR bit of the (2r+1)² window about the image R(φ) p of every
    ``stride``-th occupied cell p (centre-relative ``pts``) in the same map: NEAR if an
    occupied cell is in it, CLEAR if all of it is free (a window leaving the map is
    neither). Without ``near_too`` only CLEAR is looked for, and a window's scan stops at
    its first cell that is not free. Looked up at the few images rather than marked
    map-wide."""
    h, w = codes.shape
    out = np.zeros((pts.shape[0] + stride - 1) // stride, np.uint8)
    for n in range(out.shape[0]):
        k = n * stride
        x = c * pts[k, 0] - s * pts[k, 1]
        y = s * pts[k, 0] + c * pts[k, 1]
        col = math.floor(cx + x * inv_res)
        row = math.floor(cy + y * inv_res)
        if row < r or col < r or row + r >= h or col + r >= w:
            continue
        near = False
        clear = True
        for i in range(row - r, row + r + 1):
            for j in range(col - r, col + r + 1):
                v = codes[i, j]
                if v == OCC:
                    near = True
                    break
                if v != FREE:
                    clear = False
                    if not near_too:
                        break
            if near or not (clear or near_too):
                break
        out[n] = NEAR if near else (CLEAR if clear else 0)
    return out


@njit(cache=True, nogil=True)
def _votes(
    pts: FloatArray,
    marks: UInt8Array,
    cx: float,
    cy: float,
    inv_res: float,
    c0: float,
    s0: float,
    t0x: float,
    t0y: float,
    c1: float,
    s1: float,
    t1x: float,
    t1y: float,
) -> tuple[int, int]:
    """Σ vote(T0 p) - vote(T1 p) over ``pts`` for two rigid transforms p -> R p + t of
    them into the map of ``marks``, and the votes cast."""
    margin = 0
    cast = 0
    for k in range(pts.shape[0]):
        px, py = pts[k, 0], pts[k, 1]
        m0 = _mark_at(marks, cx, cy, inv_res, c0 * px - s0 * py + t0x, s0 * px + c0 * py + t0y)
        m1 = _mark_at(marks, cx, cy, inv_res, c1 * px - s1 * py + t1x, s1 * px + c1 * py + t1y)
        v0 = (1 if m0 & NEAR else 0) - (1 if m0 & CLEAR else 0)
        v1 = (1 if m1 & NEAR else 0) - (1 if m1 & CLEAR else 0)
        margin += v0 - v1
        if v0 != 0 or v1 != 0:
            cast += 1
    return margin, cast


@njit(cache=True, nogil=True)
def rival_margin_kernel(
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
    theta0: float,
    t0x: float,
    t0y: float,
    theta1: float,
    t1x: float,
    t1y: float,
) -> tuple[int, int]:
    """Margin of (θ0, t0) over (θ1, t1) from A's and B's breaking cells, and votes cast.

    B's cells go into A by p = R(θ) q + t, A's into B by the inverse q = R(-θ) p - R(-θ) t.
    """
    c0, s0, c1, s1 = math.cos(theta0), math.sin(theta0), math.cos(theta1), math.sin(theta1)
    mb, nb = _votes(pb, marks_a, ca_x, ca_y, inv_res_a, c0, s0, t0x, t0y, c1, s1, t1x, t1y)
    i0x, i0y = -(c0 * t0x + s0 * t0y), -(-s0 * t0x + c0 * t0y)
    i1x, i1y = -(c1 * t1x + s1 * t1y), -(-s1 * t1x + c1 * t1y)
    ma, na = _votes(pa, marks_b, cb_x, cb_y, inv_res_b, c0, -s0, i0x, i0y, c1, -s1, i1x, i1y)
    return ma + mb, na + nb


def rotation_images_py(m: GridMap, angle: float, r: int) -> UInt8Array:
    """Reference of :func:`rotation_images` (every cell, NEAR and CLEAR looked for) by
    window counts over the whole map."""
    near = window_count(m.codes == OCC, r) > 0
    clear = window_count(m.codes == FREE, r) == (2 * r + 1) ** 2
    cx, cy = m.center_cells()
    c, s = math.cos(angle), math.sin(angle)
    out = []
    for x, y in m.occupied_offsets().tolist():
        col = math.floor(cx + (c * x - s * y) / m.resolution)
        row = math.floor(cy + (s * x + c * y) / m.resolution)
        inside = r <= row < m.height - r and r <= col < m.width - r
        bits = 0
        if inside:
            bits = NEAR if near[row, col] else (CLEAR if clear[row, col] else 0)
        out.append(bits)
    return np.array(out, np.uint8)


def angle_key(angle: float) -> int:
    """An angle as whole tenths of a degree in [0, 3600): the memo key of its images."""
    return round(math.degrees(angle) * 10.0) % 3600


class Evidence:
    """A map's tolerance marks, for votes, and its occupied cells' images under rotations
    about the centre, for the symmetry test and the breaking cells (both memoised).

    ``r_vote`` is the tolerance (cells) of a vote; ``r_mirror`` that of the symmetry test,
    larger because a centre error e moves a wall's image under φ by 2 e sin(φ/2); no cell
    in the robot ``band`` breaks a symmetry.
    """

    def __init__(
        self, m: GridMap, occ: Points, r_vote: int, r_mirror: int, band: Band | None = None
    ) -> None:
        self.map = m
        self.occ = np.ascontiguousarray(occ, np.float64)
        self.static = outside_band(self.occ, band)
        self.marks = tolerance_marks(m.codes, r_vote)
        self.cx, self.cy = m.center_cells()
        self.inv_res = 1.0 / m.resolution
        self.r_mirror = r_mirror
        self._images: dict[tuple[int, int, bool], UInt8Array] = {}
        self._breaking: dict[int, FloatArray] = {}

    def images(self, angle: float, stride: int = 1, near_too: bool = False) -> UInt8Array:
        """Bits of :func:`rotation_images` for every ``stride``-th occupied cell."""
        key = (angle_key(angle), stride, near_too)
        got = self._images.get(key)
        if got is None:
            got = rotation_images(
                self.occ, self.map.codes, self.cx, self.cy, self.inv_res, self.r_mirror,
                math.cos(angle), math.sin(angle), stride, near_too,
            )  # fmt: skip
            self._images[key] = got
        return got

    def breaking(self, angle: float) -> FloatArray:
        """Occupied cells whose image under +angle or -angle is clear: those that break a
        symmetry by angle, and for either sign of it, so that the margin of θ over θ + φ
        is minus that of θ + φ over θ; outside the robot band."""
        key = min(angle_key(angle), angle_key(-angle))
        got = self._breaking.get(key)
        if got is None:
            mask = (((self.images(angle) | self.images(-angle)) & CLEAR) != 0) & self.static
            got = np.ascontiguousarray(self.occ[mask])
            self._breaking[key] = got
        return got


SYMMETRY_ORDERS = (3, 4, 5, 6, 8)
"""Orders of rotational symmetry looked for besides 2 (rotations by 360°/n)."""
MAX_ORDER = 12
"""Largest group whose rivals are checked: a round room is symmetric under every angle,
and 30° apart is as fine as the rivals need be (the search's own peaks are finer)."""
SYMMETRY_STRIDE = 4
"""The symmetry test looks at every 4th occupied cell: it needs a fraction, not cells."""


def symmetric_fraction(maps: list[Evidence], angle: float) -> float:
    """Of the occupied cells whose image under the rotation the maps decide (occupied
    near it, or free all around), the fraction that are symmetric; pooled over the maps."""
    near = decided = 0
    for e in maps:
        bits = e.images(angle, SYMMETRY_STRIDE, near_too=True)
        near += int(np.count_nonzero(bits & NEAR))
        decided += int(np.count_nonzero(bits))
    return near / decided if decided else 0.0


def symmetry_order(maps: list[Evidence], threshold: float) -> int:
    """The order N of the scene's rotational symmetry group about the centre, as the maps
    show it: the least common multiple of 2 and every order n whose rotation by 360°/n
    leaves at least ``threshold`` of the decided cells symmetric (at most MAX_ORDER). An
    order whose divisor > 2 was not found is not looked for: a 6-fold scene is 3-fold."""
    found = [2]
    for n in SYMMETRY_ORDERS:
        if any(n % d == 0 and d not in found for d in SYMMETRY_ORDERS if d < n):
            continue
        if symmetric_fraction(maps, 2.0 * math.pi / n) >= threshold:
            found.append(n)
    return min(math.lcm(*found), MAX_ORDER)


def rival_margin(
    a: Evidence,
    b: Evidence,
    theta: float,
    t: tuple[float, float],
    theta_rival: float,
    t_rival: tuple[float, float],
) -> tuple[int, int]:
    """(margin, votes) of B rotated into A by θ and shifted by t over the rival θ' = θ + φ
    shifted by ``t_rival``, from the cells that break the symmetry by φ.

    Each hypothesis should be judged at its own best shift: with the centres off by a few
    centimetres, a symmetric scene's rival explains the maps as well as the truth, but
    only at another shift, and judged at the truth's shift it would lose for no reason.
    With each at its own, the margin of θ over θ' is minus that of θ' over θ.
    """
    phi = theta_rival - theta
    return rival_margin_kernel(
        a.breaking(phi), a.marks, a.cx, a.cy, a.inv_res,
        b.breaking(phi), b.marks, b.cx, b.cy, b.inv_res,
        theta, t[0], t[1], theta_rival, t_rival[0], t_rival[1],
    )  # fmt: skip


def rival_margin_py(
    a: GridMap,
    b: GridMap,
    theta: float,
    t: tuple[float, float],
    theta_rival: float,
    t_rival: tuple[float, float],
    r_vote: int,
    r_mirror: int,
    band: Band | None = None,
) -> tuple[int, int]:
    """Plain-Python reference of :func:`rival_margin`, written from the definitions: the
    breaking cells by window counts, none in the robot band, both hypotheses applied
    explicitly to each of them."""

    def cell(m: GridMap, x: float, y: float) -> tuple[int, int]:
        cx, cy = m.center_cells()
        return math.floor(cy + y / m.resolution), math.floor(cx + x / m.resolution)

    def mark(m: GridMap, marks: UInt8Array, x: float, y: float) -> int:
        row, col = cell(m, x, y)
        if 0 <= row < m.height and 0 <= col < m.width:
            return int(marks[row, col])
        return 0

    def clear_at(m: GridMap, x: float, y: float) -> bool:
        row, col = cell(m, x, y)
        r = r_mirror
        if row < r or col < r or row + r >= m.height or col + r >= m.width:
            return False
        window = m.codes[row - r : row + r + 1, col - r : col + r + 1]
        return bool(np.all(window == FREE))

    def vote(v: int) -> int:
        return (1 if v & NEAR else 0) - (1 if v & CLEAR else 0)

    phi = theta_rival - theta
    margin = cast = 0
    for src, dst, inverse in ((a, b, True), (b, a, False)):
        other = tolerance_marks_py(dst.codes, r_vote)
        for x0, y0 in src.occupied_offsets().tolist():
            images = [(math.cos(f) * x0 - math.sin(f) * y0, math.sin(f) * x0 + math.cos(f) * y0)
                      for f in (phi, -phi)]  # fmt: skip
            if not any(clear_at(src, x, y) for x, y in images):
                continue
            if band is not None and band[0] <= math.hypot(x0, y0) <= band[1]:
                continue
            votes = []
            for th, sh in ((theta, t), (theta_rival, t_rival)):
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
