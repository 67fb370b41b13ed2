"""The modified similarity index ω̃ (eq. 3.11) and the brute-force rotation search (§3.3.1).

ω̃ = agr / (agr + dis): agr counts cells occupied in both maps, dis cells occupied in one
and free in the other; free-free and unknown cells are ignored. Only occupied cells can
change either count, so instead of rotating a whole image per angle we rotate the
occupied-cell coordinates of each map about the centre and look them up in the other
(A's occupied cells decide agr and A-occupied/B-free, B's occupied cells B-occupied/A-free).
That makes one evaluation O(occupied cells) rather than O(ROI cells).

Angles are radians inside; ``theta`` is the rotation that brings map B into map A's frame
about the centres, p_A = c_A + R(θ)(p_B - c_B) + t, counter-clockwise positive (eq. 3.9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import Float32Array, FloatArray, Int64Array, UInt8Array
from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap

WHOLE = 1e9
"""``half`` of a whole-map scan: no square limits the counting."""


@njit(cache=True, nogil=True)
def scan_agreement(
    pa: Float32Array,
    flat_b: UInt8Array,
    width_b: int,
    ob_x: float,
    ob_y: float,
    inv_res_b: float,
    pb: Float32Array,
    flat_a: UInt8Array,
    width_a: int,
    oa_x: float,
    oa_y: float,
    inv_res_a: float,
    half: float,
    poses: FloatArray,
    weight_b: int,
) -> tuple[Int64Array, Int64Array]:
    """(agr, dis) of eq. 3.11 for B brought into A by each pose (θ, tx, ty) of ``poses``.

    ``pa``/``pb`` are occupied cells relative to each centre (metres); ``flat_*`` are padded
    code rasters (:class:`Prepared`) wide enough that no lookup leaves them, which keeps
    the inner loops free of bounds checks and branches. The codes are chosen so that
    ``code >> 1`` is "occupied" and ``code & 1`` "free". Counting is limited to A's square
    of half side ``half`` about the centre (``pa`` must already lie in it). A's cells go
    into B by q = R(-θ)(p - t), B's into A by p = R(θ) q + t. B's disagreements count
    ``weight_b`` times each, for a B side subsampled that much more sparsely than A's.
    """
    n = poses.shape[0]
    agr = np.zeros(n, np.int64)
    dis = np.zeros(n, np.int64)
    ax = (pa[:, 0] * np.float32(inv_res_b)).astype(np.float32)
    ay = (pa[:, 1] * np.float32(inv_res_b)).astype(np.float32)
    bx = (pb[:, 0] * np.float32(inv_res_a)).astype(np.float32)
    by = (pb[:, 1] * np.float32(inv_res_a)).astype(np.float32)
    # per pose: first the raster indices (a loop the compiler vectorises), then the lookups
    ia = np.empty(ax.shape[0], np.int32)
    ib = np.empty(bx.shape[0], np.int32)
    clip = half < WHOLE
    mb = np.ones(bx.shape[0], np.uint8)
    h = np.float32(half * inv_res_a)
    wb = np.int32(width_b)
    wa = np.int32(width_a)
    for i in range(n):
        cf = math.cos(poses[i, 0])
        sf = math.sin(poses[i, 0])
        c = np.float32(cf)
        s = np.float32(sf)
        # the shift folded into the raster offsets (cells of the raster looked up)
        txb, tyb = poses[i, 1] * inv_res_b, poses[i, 2] * inv_res_b
        obx = np.float32(ob_x - (cf * txb + sf * tyb))
        oby = np.float32(ob_y - (-sf * txb + cf * tyb))
        sx = np.float32(poses[i, 1] * inv_res_a)
        sy = np.float32(poses[i, 2] * inv_res_a)
        oax = np.float32(oa_x) + sx
        oay = np.float32(oa_y) + sy
        for k in range(ax.shape[0]):
            row = np.int32(oby - s * ax[k] + c * ay[k])
            ia[k] = row * wb + np.int32(obx + c * ax[k] + s * ay[k])
        if clip:
            for k in range(bx.shape[0]):
                x = c * bx[k] - s * by[k]
                y = s * bx[k] + c * by[k]
                mb[k] = (abs(x + sx) <= h) & (abs(y + sy) <= h)
                ib[k] = np.int32(oay + y) * wa + np.int32(oax + x)
        else:
            for k in range(bx.shape[0]):
                x = c * bx[k] - s * by[k]
                y = s * bx[k] + c * by[k]
                ib[k] = np.int32(oay + y) * wa + np.int32(oax + x)
        g = 0
        d = 0
        for k in range(ia.shape[0]):
            v = flat_b[ia[k]]
            g += v >> 1
            d += v & 1
        db = 0
        for k in range(ib.shape[0]):
            db += flat_a[ib[k]] & mb[k]
        agr[i] = g
        dis[i] = d + weight_b * db
    return agr, dis


def agreement_counts_py(
    a: GridMap, b: GridMap, theta: float, half: float, t: tuple[float, float] = (0.0, 0.0)
) -> tuple[int, int]:
    """Plain-Python reference of :func:`scan_agreement` at one angle, for the tests."""
    c, s = math.cos(theta), math.sin(theta)
    acx, acy = a.center_cells()
    bcx, bcy = b.center_cells()

    def code(m: GridMap, cx: float, cy: float, x: float, y: float) -> int:
        col = math.floor(cx + x / m.resolution)
        row = math.floor(cy + y / m.resolution)
        if 0 <= row < m.height and 0 <= col < m.width:
            return int(m.codes[row, col])
        return UNKNOWN

    agr = dis = 0
    for x0, y0 in a.occupied_offsets().tolist():
        if half > 0.0 and (abs(x0) > half or abs(y0) > half):
            continue
        x, y = x0 - t[0], y0 - t[1]
        v = code(b, bcx, bcy, c * x + s * y, -s * x + c * y)
        agr += v == OCC
        dis += v == FREE
    for x0, y0 in b.occupied_offsets().tolist():
        x, y = c * x0 - s * y0 + t[0], s * x0 + c * y0 + t[1]
        if half > 0.0 and (abs(x) > half or abs(y) > half):
            continue
        dis += code(a, acx, acy, x, y) == FREE
    return agr, dis


def omega(agr: int | npt.NDArray[Any], dis: int | npt.NDArray[Any]) -> FloatArray:
    """ω̃ (eq. 3.11), 0 where nothing was counted."""
    agr_f = np.asarray(agr, np.float64)
    return agr_f / np.maximum(agr_f + np.asarray(dis, np.float64), 1.0)


def omega_of(agr: int, dis: int) -> float:
    """ω̃ of one pair of counts (plain floats: cheaper than a 0-d array)."""
    return agr / (agr + dis) if agr + dis else 0.0


def padded_raster(m: GridMap, radius: float) -> tuple[UInt8Array, float, float]:
    """m's codes on a square of half side ``radius`` about the centre (unknown outside the
    map), flattened, and the centre's position on it in cells."""
    cx, cy = m.center_cells()
    r = math.ceil(radius / m.resolution) + 2
    n = 2 * r
    out = np.zeros((n, n), np.uint8)
    x0, y0 = math.floor(cx) - r, math.floor(cy) - r
    ys, ye = max(y0, 0), min(y0 + n, m.height)
    xs, xe = max(x0, 0), min(x0 + n, m.width)
    if ys < ye and xs < xe:
        out[ys - y0 : ye - y0, xs - x0 : xe - x0] = m.codes[ys:ye, xs:xe]
    return out, cx - x0, cy - y0


SQRT2 = math.sqrt(2.0)
COARSE_EVERY = 2
"""The coarse 1° search looks at every second occupied cell of A's ROI: it only has to land
within the fine span of the best angle, which the subsets do as well as all the cells
(bench/merge.py) in a third of the time. The fine search and the verification use them all."""
REACH_SPARSER = 2
"""...and at every (COARSE_EVERY · REACH_SPARSER)-th of B's reach, each of those
disagreements counted REACH_SPARSER times so that ω̃ is estimated without bias: B's side
is the larger one (the ROI's circumcircle against its square; a room's walls)."""


@njit(cache=True, nogil=True)
def split_points(
    occ: Float32Array, half: float, reach: float, every_roi: int, every_reach: int
) -> tuple[Float32Array, Float32Array, Float32Array, Float32Array, float, float]:
    """From a map's occupied offsets, in one pass: those in the square ROI of half side
    ``half``, those within ``reach`` of the centre, every ``every_*``-th of each (the
    coarse search's subsets), and the largest distance from the centre of all and of the
    reach."""
    n = occ.shape[0]
    in_roi = np.empty(n, np.int64)
    in_reach = np.empty(n, np.int64)
    n_roi = 0
    n_reach = 0
    occ_r2 = 0.0
    reach_r2 = 0.0
    for k in range(n):
        x = float(occ[k, 0])
        y = float(occ[k, 1])
        d2 = x * x + y * y
        occ_r2 = max(occ_r2, d2)
        if abs(x) <= half and abs(y) <= half:
            in_roi[n_roi] = k
            n_roi += 1
        if d2 <= reach * reach:
            in_reach[n_reach] = k
            n_reach += 1
            reach_r2 = max(reach_r2, d2)
    roi = occ[in_roi[:n_roi]]
    near = occ[in_reach[:n_reach]]
    return (
        roi,
        near,
        roi[::every_roi].copy(),
        near[::every_reach].copy(),
        math.sqrt(occ_r2),
        math.sqrt(reach_r2),
    )


@dataclass(frozen=True, eq=False)
class Prepared:
    """A map ready for the kernels: a padded code raster and its occupied offsets.

    ``roi`` holds the occupied cells inside the square ROI (the A side of a search),
    ``reach`` those within the ROI's circumcircle (the B side: what can rotate into it),
    ``occ`` all of them (whole-map verification); float32 metres about the centre.
    The raster covers ``radius`` about the centre, so lookups of points up to that far
    need no bounds checks (:func:`scan_poses` refuses points that could reach farther).
    """

    map: GridMap
    flat: UInt8Array
    width: int
    ox: float
    oy: float
    inv_res: float
    radius: float
    occ: Float32Array
    roi: Float32Array
    reach: Float32Array
    roi_coarse: Float32Array
    reach_coarse: Float32Array
    half: float
    occ_r: float
    reach_r: float

    @classmethod
    def of(cls, m: GridMap, roi_size: float, radius: float | None = None) -> Prepared:
        """``radius`` defaults to the map's own extent; a merge passes the largest of all."""
        radius = max(radius if radius is not None else m.extent(), 0.5 * roi_size * SQRT2)
        raster, ox, oy = padded_raster(m, radius)
        occ = m.occupied_offsets().astype(np.float32)
        return cls.of_raster(m, raster.ravel(), raster.shape[1], ox, oy, radius, occ, roi_size)

    @classmethod
    def of_canvas(cls, m: GridMap, roi_size: float, occ: Float32Array) -> Prepared:
        """A square canvas centred on its centre (a superposition) used as its own raster:
        only its ROI is ever looked up, so it needs no padded copy. ``occ``: its occupied
        offsets, which the superposition kernel hands over as it draws."""
        n = m.width
        if m.height != n or n % 2 or m.center_cells() != (n / 2, n / 2):
            raise ValueError("a canvas must be square and centred on its centre")
        radius = (n / 2 - 1) * m.resolution
        return cls.of_raster(m, m.codes.ravel(), n, n / 2, n / 2, radius, occ, roi_size)

    @classmethod
    def of_raster(
        cls,
        m: GridMap,
        flat: UInt8Array,
        width: int,
        ox: float,
        oy: float,
        radius: float,
        occ: Float32Array,
        roi_size: float,
    ) -> Prepared:
        half = 0.5 * roi_size
        occ = np.ascontiguousarray(occ, np.float32)
        roi, reach, roi_coarse, reach_coarse, occ_r, reach_r = split_points(
            occ, half, half * SQRT2 + m.resolution, COARSE_EVERY, COARSE_EVERY * REACH_SPARSER
        )
        return cls(
            m, flat, width, ox, oy, 1.0 / m.resolution, radius, occ, roi, reach, roi_coarse,
            reach_coarse, half, occ_r, reach_r,
        )  # fmt: skip


def scan_poses(
    a: Prepared, b: Prepared, poses: FloatArray, *, roi: bool, coarse: bool = False
) -> tuple[Int64Array, Int64Array]:
    """(agr, dis) of B brought into A by each (θ, tx, ty), on A's ROI or the whole maps;
    ``coarse``: on A's ROI, with the subset of cells of the coarse search."""
    poses = np.ascontiguousarray(poses, np.float64).reshape(-1, 3)
    shift = float(np.max(np.hypot(poses[:, 1], poses[:, 2]))) if len(poses) else 0.0
    if coarse:
        pa, pa_r, pb, pb_r, half = a.roi_coarse, a.half * SQRT2, b.reach_coarse, b.reach_r, a.half
    elif roi:
        pa, pa_r, pb, pb_r, half = a.roi, a.half * SQRT2, b.reach, b.reach_r, a.half
    else:
        pa, pa_r, pb, pb_r, half = a.occ, a.occ_r, b.occ, b.occ_r, WHOLE
    if pa_r + shift > b.radius or pb_r + shift > a.radius:
        raise ValueError("points reach beyond the prepared raster; prepare with a larger radius")
    return scan_agreement(
        pa, b.flat, b.width, b.ox, b.oy, b.inv_res, pb, a.flat, a.width, a.ox, a.oy, a.inv_res,
        half, poses, REACH_SPARSER if coarse else 1,
    )  # fmt: skip


def poses_of(angles: FloatArray, t: tuple[float, float] = (0.0, 0.0)) -> FloatArray:
    """(θ, tx, ty) rows for angles at one shift."""
    out = np.empty((len(angles), 3))
    out[:, 0] = angles
    out[:, 1], out[:, 2] = t
    return out


def counts(
    a: Prepared, b: Prepared, theta: float, *, roi: bool, t: tuple[float, float] = (0.0, 0.0)
) -> tuple[int, int]:
    """(agr, dis) of B rotated by theta (and shifted by t) into A."""
    agr, dis = scan_poses(a, b, np.array([[theta, t[0], t[1]]]), roi=roi)
    return int(agr[0]), int(dis[0])


def scan(
    a: Prepared,
    b: Prepared,
    angles: FloatArray,
    t: tuple[float, float] = (0.0, 0.0),
    *,
    coarse: bool = False,
) -> tuple[Int64Array, Int64Array]:
    """(agr, dis) on A's ROI for each angle (the brute-force search)."""
    return scan_poses(a, b, poses_of(angles, t), roi=True, coarse=coarse)


@dataclass(frozen=True, slots=True)
class Candidate:
    """A rotation hypothesis for one pair, with its ROI score and translation offset."""

    theta: float
    roi_score: float
    t: tuple[float, float] = (0.0, 0.0)


def circular_peaks(values: FloatArray, count: int) -> list[int]:
    """Indices of the ``count`` highest local maxima of a circular array (plateaus once)."""
    left = np.roll(values, 1)
    right = np.roll(values, -1)
    idx = np.nonzero((values > left) & (values >= right))[0]
    if idx.size == 0:
        idx = np.array([int(np.argmax(values))])
    order = idx[np.argsort(-values[idx], kind="stable")]
    return [int(i) for i in order[:count]]


def shift_grid(half_width: float, step: float) -> list[tuple[float, float]]:
    """Translations (metres) of the square grid |tx|, |ty| <= half_width; (0, 0) if off."""
    if half_width <= 0.0:
        return [(0.0, 0.0)]
    k = math.floor(half_width / step + 1e-9)
    g = step * np.arange(-k, k + 1)
    return [(float(x), float(y)) for x in g for y in g]


def refine(
    a: Prepared,
    b: Prepared,
    theta0: float,
    span: float,
    step: float,
    translation: float = 0.0,
    t_step: float = 0.05,
) -> Candidate:
    """Fine search ±span about theta0 (0.1° steps, §3.3.1), optionally over small shifts.

    The shift search (|t| ≤ ``translation`` per axis) absorbs an imprecise centre, the
    report's future work (§3.3.1, "imprecisions in the center coordinate").
    """
    n = round(span / step)
    angles = np.asarray(theta0 + step * np.arange(-n, n + 1), np.float64)
    shifts = shift_grid(translation, t_step)
    poses = np.vstack([poses_of(angles, t) for t in shifts])
    agr, dis = scan_poses(a, b, poses, roi=True)
    i = int(np.argmax(omega(agr, dis)))
    score = omega_of(int(agr[i]), int(dis[i]))
    return Candidate(float(poses[i, 0]), score, (float(poses[i, 1]), float(poses[i, 2])))


def coarse_angles(step: float) -> FloatArray:
    return np.arange(0.0, 2.0 * math.pi - 1e-9, step)


def align_similarity(
    a: Prepared,
    b: Prepared,
    *,
    coarse_step: float,
    fine_step: float,
    fine_span: float,
    coarse_subset: bool = True,
) -> Candidate:
    """Brute force over 360° in ``coarse_step`` (on the coarse subset of the cells unless
    told otherwise), then refine the best angle on all of them (§3.3.1).

    Only the best angle is kept, as in the report: the 180° rival that a symmetric scene
    offers is examined on the whole maps by the verification (verify.py).
    """
    angles = coarse_angles(coarse_step)
    agr, dis = scan(a, b, angles, coarse=coarse_subset)
    best = float(angles[int(np.argmax(omega(agr, dis)))])
    return refine(a, b, best, fine_span, fine_step)
