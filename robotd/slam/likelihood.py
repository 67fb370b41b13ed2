"""The beam-endpoint observation model with gmapping's kernel search (report §2.3.3).

For each beam, the cells in a (2k+1)^2 window around the endpoint are searched for a hit;
the beam's error is the distance from the endpoint to the mean hit point of the nearest one.
``score`` sums ``exp(-mu^2 / sigma)`` (what the hill climber maximises); ``likelihood`` sums
``-mu^2 / lsigma`` per matched beam and ``-0.5 / lsigma`` per unmatched one (the
log p(z | m, x) of eqs. 2.12-2.16). Both use gmapping's constants.

A cell is an obstacle here as soon as it holds a hit: slam_gmapping matches on particle
maps of endpoints only, where every visited cell is a hit (n = visits), so its fullness test
n / visits > 0.1 reduces to that; the particles' grids here also count the free-space
visits (for the published map), which the matcher ignores.

gmapping also asks that the cell one step back along the beam be free, but it computes that
cell from a wrong offset (``world2map(pfree - phit)``), so the test practically never
rejects a match. Done correctly on the particles' endpoint maps, it rejects every thick wall
and makes the score jagged at the centimetre scale: from the reference pose on Intel, hill
climbing then wandered 1.9 cm (median) instead of 0.3 cm, and the filter's error over all
relations was 2.3x larger. The test is therefore left out.

The kernels evaluate several poses per pass over the beams (the hill climber's moves, the
proposal's samples): the endpoints of one beam under nearby poses fall in the same few
tiles, which then stay in the cache.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import Float32Array, FloatArray, Int32Array
from robotd.slam.grid import NO_HIT, TILE, TILE_MASK, TILE_SHIFT, TILE_VALUES

NULL_LIKELIHOOD = -0.5
"""gmapping's log likelihood of a beam with no match, before dividing by lsigma."""
NO_MATCH_D2 = NO_HIT * NO_HIT / 4.0
"""Squared distances from here on come from cells without a hit."""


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
def _nearest_hit_d2(
    table: Int32Array,
    flat_mean: Float32Array,
    ox: float,
    oy: float,
    inv_delta: float,
    hx: float,
    hy: float,
    kernel: int,
) -> float:
    """Squared distance from (hx, hy) to the nearest mean hit point in the kernel window
    around its cell; -1 when the window holds no hit. ``flat_mean`` is the tile pool's
    mean hits raveled (cells without a hit sit at NO_HIT, far beyond any match)."""
    ny = table.shape[0] << TILE_SHIFT
    nx = table.shape[1] << TILE_SHIFT
    ix = math.floor((hx - ox) * inv_delta)
    iy = math.floor((hy - oy) * inv_delta)
    best = NO_MATCH_D2
    x0, x1 = max(ix - kernel, 0), min(ix + kernel + 1, nx)
    for y in range(max(iy - kernel, 0), min(iy + kernel + 1, ny)):
        ty = y >> TILE_SHIFT
        row = (y & TILE_MASK) * (2 * TILE)
        for x in range(x0, x1):
            t = table[ty, x >> TILE_SHIFT]
            if t < 0:
                continue
            at = t * TILE_VALUES + row + (x & TILE_MASK) * 2
            dx = hx - flat_mean[at]
            dy = hy - flat_mean[at + 1]
            best = min(best, dx * dx + dy * dy)
    return best if best < NO_MATCH_D2 else -1.0


@njit(cache=True, nogil=True)
def beam_errors(
    table: Int32Array,
    mean: Float32Array,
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
    """Squared endpoint error of each beam into ``out`` (-1 where no cell matched).

    ``table`` int32 ``(tiles_y, tiles_x)`` and ``mean`` float32 ``(slots, TILE, TILE, 2)``:
    one particle's grid (:func:`robotd.slam.grid.register_scan`); ``ox, oy, delta``: its
    corner and cell side, metres; ``pose`` float64 ``(3,)`` (metres, radians) of base_link
    in the map; ``laser`` float64, the lidar's (x, y) in base_link; ``ca``, ``sa``,
    ``ranges`` float64 ``(n,)``: each beam's cos and sin of its bearing in base_link, its
    range in metres; ``use`` bool ``(n,)``; ``kernel``: the search half-width in cells;
    ``out`` float64 ``(n,)``, square metres.
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    inv = 1.0 / delta
    flat = mean.reshape(-1)
    for k in range(ranges.shape[0]):
        out[k] = -1.0
        if use[k]:
            hx = lx + ranges[k] * (c * ca[k] - s * sa[k])
            hy = ly + ranges[k] * (s * ca[k] + c * sa[k])
            out[k] = _nearest_hit_d2(table, flat, ox, oy, inv, hx, hy, kernel)


@njit(cache=True, nogil=True)
def evaluate_poses(
    table: Int32Array,
    mean: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    poses: FloatArray,
    count: int,
    laser: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    ranges: FloatArray,
    use: npt.NDArray[np.bool_],
    kernel: int,
    sigma: float,
    likelihood: bool,
    out: FloatArray,
) -> None:
    """The score (or, with ``likelihood``, the log likelihood) of the first ``count`` rows
    of ``poses`` into ``out``, in one pass over the beams.

    ``poses`` float64 ``(>= count, 3)`` (metres, radians) and ``out`` float64
    ``(>= count,)``; ``sigma``: what divides each beam's squared error (m²), gmapping's
    ``sigma`` for the score, ``lsigma`` for the likelihood; the other arguments as for
    :func:`beam_errors`.
    """
    lx = np.empty(count)
    ly = np.empty(count)
    c = np.empty(count)
    s = np.empty(count)
    for m in range(count):
        c[m] = math.cos(poses[m, 2])
        s[m] = math.sin(poses[m, 2])
        lx[m] = poses[m, 0] + c[m] * laser[0] - s[m] * laser[1]
        ly[m] = poses[m, 1] + s[m] * laser[0] + c[m] * laser[1]
        out[m] = 0.0
    inv = 1.0 / delta
    flat = mean.reshape(-1)
    null = NULL_LIKELIHOOD / sigma
    for k in range(ranges.shape[0]):
        if not use[k]:
            continue
        r, bx, by = ranges[k], ca[k], sa[k]
        for m in range(count):
            hx = lx[m] + r * (c[m] * bx - s[m] * by)
            hy = ly[m] + r * (s[m] * bx + c[m] * by)
            d2 = _nearest_hit_d2(table, flat, ox, oy, inv, hx, hy, kernel)
            if likelihood:
                out[m] += -d2 / sigma if d2 >= 0.0 else null
            elif d2 >= 0.0:
                out[m] += math.exp(-d2 / sigma)


def beam_errors_reference(
    counts: npt.NDArray[np.int32],
    means: Float32Array,
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    beams: Beams,
    kernel: int,
) -> FloatArray:
    """Plain-Python :func:`beam_errors` on dense ``[H, W, 2]`` counts and mean hits."""
    h, w = counts.shape[:2]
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
                x, y = ix + xx, iy + yy
                if 0 <= x < w and 0 <= y < h and counts[y, x, 0] > 0:
                    mx = hx - float(means[y, x, 0])
                    my = hy - float(means[y, x, 1])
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
