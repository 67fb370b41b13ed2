"""Maps on other rasters: rotated and shifted about the centre, and superposed (§3.3.1)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from robotd.arrays import Float32Array, UInt8Array
from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap
from robotd.merge.similarity import Prepared


@njit(cache=True, nogil=True)
def resample_codes(
    codes: UInt8Array,
    cx: float,
    cy: float,
    inv_res: float,
    out_h: int,
    out_w: int,
    ocx: float,
    ocy: float,
    out_res: float,
    c: float,
    s: float,
    tx: float,
    ty: float,
) -> UInt8Array:
    """A map's codes on another raster, rotated by (c, s) and shifted by t about the centres
    (nearest cell): out cell p samples the source at R(-θ)(p - t)."""
    out = np.zeros((out_h, out_w), np.uint8)
    for i in range(out_h):
        py = (i + 0.5 - ocy) * out_res - ty
        for j in range(out_w):
            px = (j + 0.5 - ocx) * out_res - tx
            x = c * px + s * py
            y = -s * px + c * py
            col = math.floor(cx + x * inv_res)
            row = math.floor(cy + y * inv_res)
            if 0 <= row < codes.shape[0] and 0 <= col < codes.shape[1]:
                out[i, j] = codes[row, col]
    return out


def superpose_codes(a: UInt8Array, b: UInt8Array) -> UInt8Array:
    """Occupied if either is, free only if both are, unknown otherwise (§3.3.1)."""
    out = np.full(a.shape, UNKNOWN, np.uint8)
    out[(a == FREE) & (b == FREE)] = FREE
    out[(a == OCC) | (b == OCC)] = OCC
    return out


def on_canvas(
    m: GridMap, half_cells: int, res: float, theta: float, t: tuple[float, float]
) -> UInt8Array:
    """``m`` rotated by theta (and shifted) onto a square canvas centred on the centre."""
    cx, cy = m.center_cells()
    n = 2 * half_cells
    return resample_codes(
        m.codes, cx, cy, 1.0 / m.resolution, n, n, float(half_cells), float(half_cells), res,
        math.cos(theta), math.sin(theta), t[0], t[1],
    )  # fmt: skip


@njit(cache=True, nogil=True)
def superpose_kernel(
    flat_a: UInt8Array,
    width_a: int,
    oa_x: float,
    oa_y: float,
    inv_res_a: float,
    flat_b: UInt8Array,
    width_b: int,
    ob_x: float,
    ob_y: float,
    inv_res_b: float,
    n: int,
    res: float,
    c: float,
    s: float,
    tx: float,
    ty: float,
) -> tuple[UInt8Array, Float32Array]:
    """A and B (rotated by (c, s), shifted by t) superposed on the disc inscribed in an
    n x n canvas centred on the centre, in one pass: the rule of :func:`superpose_codes`;
    and the occupied cells' centres about the centre (metres, row-major order).

    ``flat_*`` are the padded rasters of :class:`Prepared` (the caller checks that the
    disc fits in them), so no lookup needs a bounds check and truncation is a floor.
    """
    out = np.zeros((n, n), np.uint8)
    occ = np.empty((n * n, 2), np.float32)
    count = 0
    half = n / 2.0
    for i in range(n):
        yc = i + 0.5 - half
        chord = math.sqrt(max(half * half - yc * yc, 0.0))
        py = yc * res
        row_a = int(oa_y + py * inv_res_a) * width_a
        for j in range(max(int(half - chord + 0.5), 0), min(int(half + chord + 0.5), n)):
            px = (j + 0.5 - half) * res
            va = flat_a[row_a + int(oa_x + px * inv_res_a)]
            x, y = px - tx, py - ty
            col = int(ob_x + (c * x + s * y) * inv_res_b)
            vb = flat_b[int(ob_y + (-s * x + c * y) * inv_res_b) * width_b + col]
            if va == OCC or vb == OCC:
                out[i, j] = OCC
                occ[count, 0] = px
                occ[count, 1] = py
                count += 1
            elif va == FREE and vb == FREE:
                out[i, j] = FREE
    return out, occ[:count].copy()


def superpose(
    a: Prepared, b: Prepared, theta: float, t: tuple[float, float], half_side: float
) -> tuple[GridMap, Float32Array]:
    """B rotated into A and superposed with A on the disc of radius ``half_side`` about the
    centre, on a square canvas centred on it (whose cell coordinates are then exactly the
    canvas middle; cells outside the disc are unknown), and its occupied offsets."""
    res = a.map.resolution
    half_cells = math.ceil(half_side / res)
    reach = half_cells * res
    if reach > a.radius or reach + math.hypot(*t) > b.radius:
        raise ValueError("the superposition reaches beyond the prepared rasters")
    codes, occ = superpose_kernel(
        a.flat, a.width, a.ox, a.oy, a.inv_res, b.flat, b.width, b.ox, b.oy, b.inv_res,
        2 * half_cells, res, math.cos(theta), math.sin(theta), t[0], t[1],
    )  # fmt: skip
    o = -half_cells * res
    return GridMap(codes, res, (o, o), (0.0, 0.0), 0.0, f"{a.map.name}+{b.map.name}"), occ
