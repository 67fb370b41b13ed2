"""Reference maps of real buildings: a corrected CARMEN log (``shared/datasets``)
rasterised from the logged scans at the logged poses, the worlds of the building merge
cases (:mod:`robotd.merge.cases`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from robotd.arrays import FloatArray, Int32Array, UInt8Array
from robotd.merge.grid import FREE, OCC, UNKNOWN
from robotd.merge.synthetic import RES
from robotd.slam.carmen import CarmenLog


@njit(cache=True, nogil=True)
def accumulate_scans(
    poses: FloatArray,
    angles: FloatArray,
    ranges: FloatArray,
    ox: float,
    oy: float,
    n: int,
    res: float,
    max_range: float,
    no_return: float,
) -> tuple[Int32Array, Int32Array]:
    """Hits and pass-throughs per cell of an n x n window (lower-left corner (ox, oy)) of
    the scans taken at ``poses`` (laser poses, x y θ): each beam passes the cells up to its
    end (sampled every half cell) and hits the end cell if it returned within
    ``max_range``; readings at or beyond ``no_return`` are the logs' no-return codes."""
    hits = np.zeros((n, n), np.int32)
    passes = np.zeros((n, n), np.int32)
    step = res / 2.0
    for s in range(poses.shape[0]):
        x0, y0, th = poses[s, 0], poses[s, 1], poses[s, 2]
        for b in range(angles.shape[1]):
            r = ranges[s, b]
            if not (r > 0.05) or r >= no_return:
                continue
            a = th + angles[s, b]
            dx, dy = math.cos(a), math.sin(a)
            end = min(r, max_range)
            last_row, last_col = -1, -1
            for k in range(int(end / step)):
                col = math.floor((x0 + dx * k * step - ox) / res)
                row = math.floor((y0 + dy * k * step - oy) / res)
                if (row != last_row or col != last_col) and 0 <= row < n and 0 <= col < n:
                    passes[row, col] += 1
                last_row, last_col = row, col
            if r < max_range:
                col = math.floor((x0 + dx * r - ox) / res)
                row = math.floor((y0 + dy * r - oy) / res)
                if 0 <= row < n and 0 <= col < n:
                    hits[row, col] += 1
                    if row == last_row and col == last_col:
                        passes[row, col] -= 1
    return hits, passes


def accumulate_scans_py(
    poses: FloatArray,
    angles: FloatArray,
    ranges: FloatArray,
    ox: float,
    oy: float,
    n: int,
    res: float,
    max_range: float,
    no_return: float,
) -> tuple[Int32Array, Int32Array]:
    """Plain-Python reference of :func:`accumulate_scans`: the cells each beam passes
    (distinct, in order, the end cell excluded when it is hit) and its end cell."""
    hits = np.zeros((n, n), np.int32)
    passes = np.zeros((n, n), np.int32)
    step = res / 2.0

    def cell(x: float, y: float) -> tuple[int, int]:
        return math.floor((y - oy) / res), math.floor((x - ox) / res)

    for (x0, y0, th), beam_angles, beam_ranges in zip(poses, angles, ranges, strict=True):
        for a, r in zip(beam_angles, beam_ranges, strict=True):
            if not r > 0.05 or r >= no_return:
                continue
            dx, dy = math.cos(th + a), math.sin(th + a)
            cells: list[tuple[int, int]] = []
            for k in range(int(min(r, max_range) / step)):
                c = cell(x0 + dx * k * step, y0 + dy * k * step)
                if not cells or cells[-1] != c:
                    cells.append(c)
            end = cell(x0 + dx * r, y0 + dy * r) if r < max_range else None
            if end is not None and cells and cells[-1] == end:
                cells.pop()
            for row, col in [*cells, *([end] if end is not None else [])]:
                if 0 <= row < n and 0 <= col < n:
                    if (row, col) == end:
                        hits[row, col] += 1
                    else:
                        passes[row, col] += 1
    return hits, passes


@dataclass(frozen=True)
class Building:
    """A corrected CARMEN log's reference map: codes on a 5 cm grid whose cell (0, 0) has
    its lower-left corner at ``origin`` (world metres), and the logged laser poses."""

    site: str
    codes: UInt8Array
    origin: tuple[float, float]
    poses: FloatArray

    @classmethod
    def from_log(cls, path: Path, max_range: float = 20.0) -> Building:
        """Occupied where a quarter of the beams reaching a cell ended there (gmapping's
        occupancy threshold), free where beams only passed; beams beyond ``max_range``
        free the cells up to it, the logs' no-return codes (>= 30 m) nothing."""
        poses: list[FloatArray] = []
        angles: list[FloatArray] = []
        ranges: list[FloatArray] = []
        for reading in CarmenLog(path).scans():
            if angles and len(reading.angles) != len(angles[0]):
                continue
            poses.append(reading.odom)
            angles.append(reading.angles)
            ranges.append(reading.ranges)
        p = np.array(poses)
        lo = p[:, :2].min(axis=0) - max_range
        hi = p[:, :2].max(axis=0) + max_range
        n = math.ceil(float(np.max(hi - lo)) / RES)
        hits, passes = accumulate_scans(
            p, np.array(angles), np.array(ranges), float(lo[0]), float(lo[1]), n, RES,
            max_range, 30.0,
        )  # fmt: skip
        codes = np.full((n, n), UNKNOWN, np.uint8)
        codes[passes > 0] = FREE
        codes[(hits > 0) & (hits >= 0.25 * (hits + passes))] = OCC
        site = path.name.split("-corrected")[0]
        return cls(site, codes, (float(lo[0]), float(lo[1])), p)

    def window(self, centre: tuple[float, float], half: float) -> UInt8Array:
        """The square of half side ``half`` about ``centre``, its middle on the centre
        (unknown beyond the reference map)."""
        n = 2 * round(half / RES)
        c0 = math.floor((centre[0] - self.origin[0]) / RES) - n // 2
        r0 = math.floor((centre[1] - self.origin[1]) / RES) - n // 2
        out = np.full((n, n), UNKNOWN, np.uint8)
        h, w = self.codes.shape
        rs, re_ = max(r0, 0), min(r0 + n, h)
        cs, ce = max(c0, 0), min(c0 + n, w)
        if rs < re_ and cs < ce:
            out[rs - r0 : re_ - r0, cs - c0 : ce - c0] = self.codes[rs:re_, cs:ce]
        return out
