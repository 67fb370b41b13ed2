"""Per-particle occupancy grids with copy-on-write tiles (report §2.3.3, last paragraph).

Each cell keeps the number of hits ``n``, the number of beams that crossed or ended in it
``visits`` (gmapping's PointAccumulator) and the mean hit point, so the likelihood can use
the mean hit position rather than the cell centre. Occupancy is ``n / visits``; a cell
never visited is unknown.

A robot's particles also trace free space (gmapping's ``generateMap``), so the best
particle's own grid is the map to publish: slam_gmapping instead re-registers every stored
scan along the best particle's path for each map update, which grows with the mission
without bound. The scan matcher looks only at the hits (as slam_gmapping runs the filter, on
maps of endpoints): a cell with a hit is an obstacle to it whatever its visits.

The report notes that copying every particle's map on resampling costs O(N M). Here a map is
a table of 8 x 8-cell tiles drawn from one shared pool, with a reference count per tile.
Resampling copies only the small tile tables; a particle that writes into a tile still
shared with others first copies that one tile (as gmapping copies the patches of its active
area). Unallocated tiles cost nothing, so the table can grow when the robot leaves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import Float32Array, FloatArray, IndexArray, Int8Array, Int32Array

TILE_SHIFT = 3
TILE = 1 << TILE_SHIFT
TILE_MASK = TILE - 1
NO_HIT = 1e10
"""The mean hit point of a cell without hits (far from anything, so the matcher's nearest-hit
search needs no test for it)."""
VISITS_LIMIT = 1 << 12
"""A cell's visits and hits are halved there, and the ratio (the occupancy) stays. Without
a bound the counts of the cells a robot passes again and again grew all day, and the map
update's encode grew with them (bench/soak.py: +47 % from 1 h to 4 h, side by side); 4096
visits still weigh a cell's occupancy and mean hit point to a fraction of a percent."""

TILE_VALUES = TILE * TILE * 2
"""Values per tile in the raveled pool: (n, visits) or the mean hit (x, y) of 64 cells."""


@njit(cache=True, nogil=True, inline="always")
def _alloc_tile(
    cnt: Int32Array,
    mean: Float32Array,
    refcount: Int32Array,
    free: Int32Array,
    state: npt.NDArray[np.int64],
    source: int,
) -> int:
    """Take a tile from the free list (or the pool's end), empty or copied from ``source``."""
    if state[0] > 0:
        state[0] -= 1
        t = int(free[state[0]])
    else:
        t = int(state[1])
        state[1] += 1
    if source >= 0:
        cnt[t] = cnt[source]
        mean[t] = mean[source]
    else:
        cnt[t] = 0
        mean[t] = NO_HIT
    refcount[t] = 1
    return t


@njit(cache=True, nogil=True)
def _take_tile(
    table: Int32Array,
    cnt: Int32Array,
    mean: Float32Array,
    refcount: Int32Array,
    free: Int32Array,
    state: npt.NDArray[np.int64],
    ty: int,
    tx: int,
) -> int:
    """Give the particle a tile of its own at (ty, tx): a new one, or a copy of the shared
    one. Kept out of the tracing loop (not inlined, not even its test), which it made
    up to 17x slower."""
    t = int(table[ty, tx])
    if t >= 0:
        refcount[t] -= 1
    t = _alloc_tile(cnt, mean, refcount, free, state, t)
    table[ty, tx] = t
    return t


@njit(cache=True, nogil=True, inline="always")
def _visit(cnt: Int32Array, at: int) -> None:
    """One more beam through the cell whose (n, visits) pair starts at ``at``."""
    if cnt[at + 1] >= VISITS_LIMIT:
        cnt[at + 1] >>= 1
        cnt[at] = (cnt[at] + 1) >> 1
    cnt[at + 1] += 1


@njit(cache=True, nogil=True, inline="always")
def _hit(cnt: Int32Array, mean: Float32Array, at: int, hx: float, hy: float) -> None:
    """One more hit at (hx, hy): the running mean of the hit points."""
    n = cnt[at] + 1
    cnt[at] = n
    if n == 1:
        mean[at] = hx
        mean[at + 1] = hy
    else:
        mx, my = float(mean[at]), float(mean[at + 1])
        mean[at] = mx + (hx - mx) / n
        mean[at + 1] = my + (hy - my) / n


@njit(cache=True, nogil=True)
def register_scan(
    table: Int32Array,
    cnt: Int32Array,
    mean: Float32Array,
    refcount: Int32Array,
    free: Int32Array,
    state: npt.NDArray[np.int64],
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    angles: FloatArray,
    ranges: FloatArray,
    max_range: float,
    max_urange: float,
    trace_free: bool,
) -> int:
    """Integrate one scan into one grid (gmapping's ``registerScan``); returns cells updated.

    With ``trace_free`` (gmapping's generateMap) every cell on the Bresenham line from the
    laser to the endpoint gets a visit, and the endpoint cell also a hit (and the hit
    point) unless the beam was cut at ``max_urange``; beams of 0 or beyond ``max_range``
    are skipped. Without it (an endpoint map, as slam_gmapping runs the filter) only
    endpoints within ``max_urange`` are recorded, as hits.

    Arrays: ``table`` int32 ``(tiles_y, tiles_x)`` this particle's tile slots (-1: none;
    a shared tile is copied before it is written); the pool ``cnt`` int32
    ``(slots, TILE, TILE, 2)`` (hits, visits), ``mean`` float32 ``(slots, TILE, TILE, 2)``
    (mean hit point, metres), ``refcount`` and ``free`` int32 ``(slots,)``, ``state`` int64
    ``(2,)`` (free-list length, high-water mark); ``pose`` float64 ``(3,)`` (x, y metres,
    θ radians) of base_link in the map, ``laser`` float64 (x, y, ...) the lidar in base_link;
    ``angles`` (radians, counter-clockwise in base_link) and ``ranges`` (metres) float64
    ``(n,)``. ``ox, oy`` is the grid's corner and ``delta`` its cell side, metres.
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    ny = table.shape[0] * TILE
    nx = table.shape[1] * TILE
    x0 = math.floor((lx - ox) / delta)
    y0 = math.floor((ly - oy) / delta)
    flat_cnt = cnt.reshape(-1)
    flat_mean = mean.reshape(-1)
    updated = 0
    for k in range(ranges.shape[0]):
        r = ranges[k]
        if not (r > 0.0) or r > max_range or (not trace_free and r > max_urange):
            continue
        cropped = r > max_urange
        d = max_urange if cropped else r
        phi = pose[2] + angles[k]
        hx = lx + d * math.cos(phi)
        hy = ly + d * math.sin(phi)
        x1 = math.floor((hx - ox) / delta)
        y1 = math.floor((hy - oy) / delta)
        x, y = (x0, y0) if trace_free else (x1, y1)
        dx, dy = abs(x1 - x), abs(y1 - y)
        sx = 1 if x1 > x else -1
        sy = 1 if y1 > y else -1
        err = dx - dy
        tile = -1  # (ty, tx) of the tile at ``base``, as one number
        base = 0
        while True:
            if 0 <= x < nx and 0 <= y < ny:
                ty, tx = y >> TILE_SHIFT, x >> TILE_SHIFT
                if ty * nx + tx != tile:
                    tile = ty * nx + tx
                    t = table[ty, tx]
                    if t < 0 or refcount[t] > 1:
                        t = _take_tile(table, cnt, mean, refcount, free, state, ty, tx)
                    base = t * TILE_VALUES
                at = base + ((y & TILE_MASK) * TILE + (x & TILE_MASK)) * 2
                _visit(flat_cnt, at)
                if x == x1 and y == y1 and not cropped:
                    _hit(flat_cnt, flat_mean, at, hx, hy)
                updated += 1
            if x == x1 and y == y1:
                break
            e2 = 2 * err
            if e2 > -dy:
                err -= dy
                x += sx
            if e2 < dx:
                err += dx
                y += sy
    return updated


@njit(cache=True, nogil=True)
def occupancy_int8(table: Int32Array, cnt: Int32Array, occ_thresh: float, out: Int8Array) -> None:
    """ROS int8 cells: -1 never visited, 100 when n / visits > occ_thresh, else 0.

    ``table`` int32 ``(tiles_y, tiles_x)``: one particle's tile slots in ``cnt`` (-1: none);
    ``cnt`` int32 ``(slots, TILE, TILE, 2)``: (hits, visits) per cell; ``out`` int8
    ``(tiles_y*TILE, tiles_x*TILE)``, row ``y``, column ``x`` from the grid's corner, filled
    in place. ``occ_thresh`` is a fraction in [0, 1].
    """
    for ty in range(table.shape[0]):
        for tx in range(table.shape[1]):
            t = table[ty, tx]
            for cy in range(TILE):
                for cx in range(TILE):
                    v = -1
                    if t >= 0:
                        visits = cnt[t, cy, cx, 1]
                        if visits > 0:
                            v = 100 if cnt[t, cy, cx, 0] > occ_thresh * visits else 0
                    out[ty * TILE + cy, tx * TILE + cx] = v


@dataclass(frozen=True, eq=False)
class GridSnapshot:
    """One particle's grid as dense arrays, to save and restore: ``counts`` [H, W, 2]
    (hits, visits), ``means`` [H, W, 2] (mean hit point, NO_HIT where none), and the world
    position of cell (0, 0)'s corner, a multiple of the tile span."""

    delta: float
    ox: float
    oy: float
    counts: Int32Array
    means: Float32Array

    def check(self) -> None:
        """Raise ValueError unless the arrays can be a grid (a loaded file is checked)."""
        h, w = self.counts.shape[:2]
        if self.counts.shape != (h, w, 2) or self.means.shape != (h, w, 2):
            raise ValueError(f"counts {self.counts.shape} and means {self.means.shape} differ")
        if h % TILE or w % TILE or not (self.delta > 0.0):
            raise ValueError(f"a {h} x {w} grid of {self.delta} m cells is not whole tiles")
        if not (math.isfinite(self.ox) and math.isfinite(self.oy)):
            raise ValueError("the grid's origin is not finite")
        if (self.counts < 0).any() or (self.counts[..., 0] > self.counts[..., 1]).any():
            raise ValueError("counts are negative or hits exceed visits")
        hit = self.counts[..., 0] > 0
        if not np.isfinite(self.means[hit]).all() or (self.means[~hit] != NO_HIT).any():
            raise ValueError("mean hits do not match the counts")


class TiledGrids:
    """The grids of all particles: tile tables ``[P, TY, TX]`` into a shared tile pool."""

    def __init__(
        self, particles: int, delta: float, xmin: float, ymin: float, xmax: float, ymax: float
    ) -> None:
        self.delta = float(delta)
        span = TILE * self.delta
        tx0, ty0 = math.floor(xmin / span), math.floor(ymin / span)
        tx1, ty1 = math.ceil(xmax / span), math.ceil(ymax / span)
        self.ox, self.oy = tx0 * span, ty0 * span
        self.tables = np.full((particles, max(ty1 - ty0, 1), max(tx1 - tx0, 1)), -1, np.int32)
        cap = 256
        self.cnt = np.zeros((cap, TILE, TILE, 2), np.int32)
        self.mean = np.full((cap, TILE, TILE, 2), NO_HIT, np.float32)
        self.refcount = np.zeros(cap, np.int32)
        self.free = np.zeros(cap, np.int32)
        self.state = np.zeros(2, np.int64)  # [free-list length, pool high-water mark]

    @property
    def particles(self) -> int:
        return int(self.tables.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """Grid size in cells (rows along +y, columns along +x)."""
        return self.tables.shape[1] * TILE, self.tables.shape[2] * TILE

    @property
    def tiles_in_use(self) -> int:
        return int(self.state[1] - self.state[0])

    def ensure_covers(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow every table (by whole tiles, with slack) so the box lies inside the grid."""
        span = TILE * self.delta
        ty, tx = self.tables.shape[1:]
        left = max(0, math.ceil((self.ox - xmin) / span))
        bottom = max(0, math.ceil((self.oy - ymin) / span))
        right = max(0, math.ceil((xmax - (self.ox + tx * span)) / span))
        top = max(0, math.ceil((ymax - (self.oy + ty * span)) / span))
        if not (left or bottom or right or top):
            return
        slack = max(4, tx // 4, ty // 4)
        pads = [p + slack if p else 0 for p in (left, bottom, right, top)]
        self.tables = np.pad(
            self.tables,
            ((0, 0), (pads[1], pads[3]), (pads[0], pads[2])),
            constant_values=-1,
        )
        self.ox -= pads[0] * span
        self.oy -= pads[1] * span

    def reserve(self, tiles: int) -> None:
        """Make room in the pool for ``tiles`` more allocations (the kernel cannot grow it)."""
        need = int(self.state[1]) + tiles
        cap = self.refcount.shape[0]
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        used = int(self.state[1])
        cnt = np.zeros((new_cap, TILE, TILE, 2), np.int32)
        cnt[:used] = self.cnt[:used]
        mean = np.zeros((new_cap, TILE, TILE, 2), np.float32)  # a tile is set when taken
        mean[:used] = self.mean[:used]
        refcount = np.zeros(new_cap, np.int32)
        refcount[:used] = self.refcount[:used]
        free = np.zeros(new_cap, np.int32)
        free[: int(self.state[0])] = self.free[: int(self.state[0])]
        self.cnt, self.mean, self.refcount, self.free = cnt, mean, refcount, free

    def tiles_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> int:
        """Upper bound of the tiles a scan inside this box can allocate."""
        span = TILE * self.delta
        ty, tx = self.tables.shape[1:]
        x0 = min(max(math.floor((xmin - self.ox) / span), 0), tx - 1)
        x1 = min(max(math.floor((xmax - self.ox) / span), 0), tx - 1)
        y0 = min(max(math.floor((ymin - self.oy) / span), 0), ty - 1)
        y1 = min(max(math.floor((ymax - self.oy) / span), 0), ty - 1)
        return (x1 - x0 + 1) * (y1 - y0 + 1)

    def register(
        self,
        particles: IndexArray,
        poses: FloatArray,
        laser: FloatArray,
        angles: FloatArray,
        ranges: FloatArray,
        max_range: float,
        max_urange: float,
        trace_free: bool,
    ) -> int:
        """Integrate one scan into each of ``particles``' grids (at their ``poses`` [M, 3]),
        growing the tables and the pool first; returns the cells updated."""
        poses = np.ascontiguousarray(poses, np.float64).reshape(-1, 3)
        ok = (ranges > 0.0) & (ranges <= (max_range if trace_free else min(max_range, max_urange)))
        if not ok.any():
            return 0
        reach = float(np.minimum(ranges[ok], max_urange).max()) + 2.0 * self.delta
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        lx = poses[:, 0] + c * laser[0] - s * laser[1]
        ly = poses[:, 1] + s * laser[0] + c * laser[1]
        box = (lx.min() - reach, ly.min() - reach, lx.max() + reach, ly.max() + reach)
        self.ensure_covers(*box)
        span = TILE * self.delta
        per_beam = math.ceil(max_urange / span) + 2 if trace_free else 1
        bound = min(self.tiles_in_box(*box), int(ok.sum()) * per_beam + 1)
        updated = 0
        for i, pose in zip(particles, poses, strict=True):
            self.reserve(bound)
            updated += register_scan(
                self.tables[i], self.cnt, self.mean, self.refcount, self.free, self.state,
                self.ox, self.oy, self.delta, pose, laser, angles, ranges, max_range, max_urange,
                trace_free,
            )  # fmt: skip
        return updated

    def resample(self, indices: IndexArray) -> None:
        """Particle i becomes a copy of old particle ``indices[i]``: tables only, tiles shared."""
        self.tables = np.ascontiguousarray(self.tables[indices])
        used = int(self.state[1])
        held = self.tables[self.tables >= 0]
        counts = np.bincount(held, minlength=used).astype(np.int32)
        self.refcount[:used] = counts[:used]
        unused = np.flatnonzero(counts[:used] == 0).astype(np.int32)
        self.free[: unused.shape[0]] = unused
        self.state[0] = unused.shape[0]

    def counts(self, particle: int) -> tuple[npt.NDArray[np.int32], Float32Array]:
        """Dense ``(n, visits)`` counts ``[H, W, 2]`` and mean hits ``[H, W, 2]`` (for tests)."""
        h, w = self.shape
        cnt = np.zeros((h, w, 2), np.int32)
        mean = np.full((h, w, 2), NO_HIT, np.float32)
        table = self.tables[particle]
        for ty, tx in zip(*np.nonzero(table >= 0), strict=True):
            t = table[ty, tx]
            sl = (slice(ty * TILE, (ty + 1) * TILE), slice(tx * TILE, (tx + 1) * TILE))
            cnt[sl] = self.cnt[t]
            mean[sl] = self.mean[t]
        return cnt, mean

    def snapshot(self, particle: int) -> GridSnapshot:
        """The particle's grid cropped to the tiles it holds."""
        rows, cols = np.nonzero(self.tables[particle] >= 0)
        if rows.size == 0:
            empty = np.zeros((0, 0, 2), np.int32)
            return GridSnapshot(self.delta, self.ox, self.oy, empty, empty.astype(np.float32))
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        cnt, mean = self.counts(particle)
        sl = (slice(r0 * TILE, r1 * TILE), slice(c0 * TILE, c1 * TILE))
        span = TILE * self.delta
        return GridSnapshot(
            self.delta,
            self.ox + c0 * span,
            self.oy + r0 * span,
            np.ascontiguousarray(cnt[sl]),
            np.ascontiguousarray(mean[sl]),
        )

    def restore(self, snap: GridSnapshot) -> None:
        """Every particle's grid becomes the snapshot (its tiles shared by all)."""
        snap.check()
        h, w = snap.counts.shape[:2]
        if h == 0:
            return
        if not math.isclose(snap.delta, self.delta, rel_tol=1e-9):
            raise ValueError(f"a grid of {snap.delta} m cells into one of {self.delta} m")
        self.ensure_covers(snap.ox, snap.oy, snap.ox + w * self.delta, snap.oy + h * self.delta)
        span = TILE * self.delta
        tx0, ty0 = round((snap.ox - self.ox) / span), round((snap.oy - self.oy) / span)
        blocks = snap.counts[..., 1].reshape(h // TILE, TILE, w // TILE, TILE).any(axis=(1, 3))
        self.tables[:] = -1
        self.state[:] = 0
        self.reserve(int(blocks.sum()))
        for ty, tx in zip(*np.nonzero(blocks), strict=True):
            t = int(self.state[1])
            self.state[1] += 1
            sl = (slice(ty * TILE, (ty + 1) * TILE), slice(tx * TILE, (tx + 1) * TILE))
            self.cnt[t] = snap.counts[sl]
            self.mean[t] = snap.means[sl]
            self.refcount[t] = self.particles
            self.tables[:, ty0 + ty, tx0 + tx] = t

    def occupancy(self, particle: int, occ_thresh: float) -> Int8Array:
        """The particle's map in the ROS int8 convention, rows along +y."""
        out = np.empty(self.shape, np.int8)
        occupancy_int8(self.tables[particle], self.cnt, occ_thresh, out)
        return out

    def memory_bytes(self) -> int:
        """Bytes of the tiles in use plus all tile tables."""
        per_tile = TILE * TILE * 2 * (4 + 4)
        return self.tiles_in_use * per_tile + int(self.tables.nbytes)


def bresenham(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    """The cells of the line from (x0, y0) to (x1, y1), both included (reference)."""
    cells = []
    dx, dy = abs(x1 - x0), abs(y1 - y0)
    sx = 1 if x1 > x0 else -1
    sy = 1 if y1 > y0 else -1
    err = dx - dy
    x, y = x0, y0
    while True:
        cells.append((x, y))
        if x == x1 and y == y1:
            return cells
        e2 = 2 * err
        if e2 > -dy:
            err -= dy
            x += sx
        if e2 < dx:
            err += dx
            y += sy


def register_scan_reference(
    cnt: npt.NDArray[np.int64],
    sums: FloatArray,
    ox: float,
    oy: float,
    delta: float,
    pose: FloatArray,
    laser: FloatArray,
    angles: FloatArray,
    ranges: FloatArray,
    max_range: float,
    max_urange: float,
    trace_free: bool,
) -> None:
    """Plain-Python :func:`register_scan` on dense ``[H, W, 2]`` counts and hit-point sums."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    x0, y0 = math.floor((lx - ox) / delta), math.floor((ly - oy) / delta)
    for a, r in zip(angles, ranges, strict=True):
        if not r > 0.0 or r > max_range or (not trace_free and r > max_urange):
            continue
        cropped = r > max_urange
        d = max_urange if cropped else r
        hx, hy = lx + d * math.cos(pose[2] + a), ly + d * math.sin(pose[2] + a)
        x1, y1 = math.floor((hx - ox) / delta), math.floor((hy - oy) / delta)
        line = bresenham(x0, y0, x1, y1) if trace_free else [(x1, y1)]
        for x, y in line:
            if not (0 <= x < cnt.shape[1] and 0 <= y < cnt.shape[0]):
                continue
            cnt[y, x, 1] += 1
            if (x, y) == (x1, y1) and not cropped:
                cnt[y, x, 0] += 1
                sums[y, x, 0] += hx
                sums[y, x, 1] += hy
