"""The beam-endpoint observation model with gmapping's kernel search (report §2.3.3).

For each beam, the cells in a (2k+1)^2 window around the endpoint are searched for an
obstacle (n / visits > 0.1); the beam's error is the distance from the endpoint to the mean
hit point of the nearest one. ``score`` sums ``exp(-mu^2 / sigma)`` (what the hill climber
maximises); ``likelihood`` sums ``-mu^2 / lsigma`` per matched beam and ``-0.5 / lsigma``
per unmatched one (the log p(z | m, x) of eqs. 2.12-2.16). Both use gmapping's constants.

gmapping also asks that the cell one step back along the beam be free, but it computes that
cell from a wrong offset (``world2map(pfree - phit)``), so the test practically never
rejects a match. Done correctly on the particles' endpoint-only maps, it rejects every
thick wall and makes the score jagged at the centimetre scale: from the reference pose on
Intel, hill climbing then wandered 1.9 cm (median) instead of 0.3 cm, and the filter's
error over all relations was 2.3x larger. The test is therefore left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.slam.grid import FULLNESS, TILE_MASK, TILE_SHIFT

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]
NULL_LIKELIHOOD = -0.5
"""gmapping's log likelihood of a beam with no match, before dividing by lsigma."""


@dataclass(frozen=True, slots=True)
class Beams:
    """One scan prepared for matching: unit directions in the laser frame and ranges.

    ``use`` marks the beams the likelihood looks at (within maxUrange, not 0, every
    ``lskip + 1``-th), so the kernels skip the rest without re-testing.
    """

    ca: FloatArray
    sa: FloatArray
    ranges: FloatArray
    use: npt.NDArray[np.bool_]

    @classmethod
    def prepare(
        cls, angles: FloatArray, ranges: FloatArray, max_urange: float, lskip: int
    ) -> Beams:
        ranges = np.ascontiguousarray(ranges, np.float64)
        use = (ranges > 0.0) & (ranges <= max_urange)
        if lskip > 0:
            keep = np.zeros_like(use)
            keep[:: lskip + 1] = True
            use &= keep
        return cls(np.cos(angles), np.sin(angles), ranges, use)


@njit(cache=True, nogil=True, inline="always")
def _counts(table: IntArray, cnt: IntArray, x: int, y: int) -> tuple[int, int, int]:
    """(tile, n, visits) of cell (x, y); tile -1 and visits 0 when unknown."""
    if x < 0 or y < 0:
        return -1, 0, 0
    ty, tx = y >> TILE_SHIFT, x >> TILE_SHIFT
    if ty >= table.shape[0] or tx >= table.shape[1]:
        return -1, 0, 0
    t = table[ty, tx]
    if t < 0:
        return -1, 0, 0
    return t, cnt[t, y & TILE_MASK, x & TILE_MASK, 0], cnt[t, y & TILE_MASK, x & TILE_MASK, 1]


@njit(cache=True, nogil=True)
def beam_errors(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    out: FloatArray,
) -> None:
    """Squared endpoint error of each beam into ``out`` (-1 where no cell matched)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    for k in range(ranges.shape[0]):
        out[k] = -1.0
        if not use[k]:
            continue
        ux = c * ca[k] - s * sa[k]
        uy = s * ca[k] + c * sa[k]
        hx = lx + ranges[k] * ux
        hy = ly + ranges[k] * uy
        ix = math.floor((hx - ox) / delta)
        iy = math.floor((hy - oy) / delta)
        best = -1.0
        for yy in range(-kernel, kernel + 1):
            for xx in range(-kernel, kernel + 1):
                t, n, visits = _counts(table, cnt, ix + xx, iy + yy)
                if visits == 0 or n <= FULLNESS * visits:
                    continue
                cy, cx = (iy + yy) & TILE_MASK, (ix + xx) & TILE_MASK
                mx = hx - acc[t, cy, cx, 0] / n
                my = hy - acc[t, cy, cx, 1] / n
                d2 = mx * mx + my * my
                if best < 0.0 or d2 < best:
                    best = d2
        out[k] = best


@njit(cache=True, nogil=True)
def scan_score(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    sigma: float,
    work: FloatArray,
) -> float:
    """gmapping's ``score``: sum over matched beams of exp(-mu^2 / sigma)."""
    beam_errors(table, acc, cnt, ox, oy, delta, pose, laser, ca, sa, ranges, use, kernel, work)
    total = 0.0
    for k in range(work.shape[0]):
        if work[k] >= 0.0:
            total += math.exp(-work[k] / sigma)
    return total


@njit(cache=True, nogil=True)
def scan_likelihood(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    lsigma: float,
    work: FloatArray,
) -> float:
    """gmapping's ``likelihoodAndScore`` log likelihood: -mu^2/lsigma, or -0.5/lsigma."""
    beam_errors(table, acc, cnt, ox, oy, delta, pose, laser, ca, sa, ranges, use, kernel, work)
    total = 0.0
    for k in range(work.shape[0]):
        if not use[k]:
            continue
        total += -work[k] / lsigma if work[k] >= 0.0 else NULL_LIKELIHOOD / lsigma
    return total


def beam_errors_reference(
    counts: npt.NDArray[np.int32],
    sums: npt.NDArray[np.float32],
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    beams: Beams,
    kernel: int,
) -> FloatArray:
    """Plain-Python :func:`beam_errors` on dense ``[H, W, 2]`` counts and hit sums."""
    h, w = counts.shape[:2]

    def cell(x: int, y: int) -> tuple[int, int]:
        if 0 <= x < w and 0 <= y < h:
            return int(counts[y, x, 0]), int(counts[y, x, 1])
        return 0, 0

    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    out = np.full(beams.ranges.shape[0], -1.0)
    for k in np.flatnonzero(beams.use):
        ux, uy = c * beams.ca[k] - s * beams.sa[k], s * beams.ca[k] + c * beams.sa[k]
        hx, hy = lx + beams.ranges[k] * ux, ly + beams.ranges[k] * uy
        ix, iy = math.floor((hx - ox) / delta), math.floor((hy - oy) / delta)
        errors = []
        for yy in range(-kernel, kernel + 1):
            for xx in range(-kernel, kernel + 1):
                n, visits = cell(ix + xx, iy + yy)
                if visits > 0 and n > FULLNESS * visits:
                    mx = hx - sums[iy + yy, ix + xx, 0] / n
                    my = hy - sums[iy + yy, ix + xx, 1] / n
                    errors.append(mx * mx + my * my)
        if errors:
            out[k] = min(errors)
    return out


def score_reference(errors: FloatArray, sigma: float) -> float:
    return float(sum(math.exp(-e / sigma) for e in errors if e >= 0.0))


def likelihood_reference(errors: FloatArray, use: npt.NDArray[np.bool_], lsigma: float) -> float:
    return float(
        sum(
            -e / lsigma if e >= 0.0 else NULL_LIKELIHOOD / lsigma
            for e, u in zip(errors, use, strict=True)
            if u
        )
    )
