"""Per-particle occupancy grids with copy-on-write tiles (report §2.3.3, last paragraph).

Each cell keeps gmapping's counts: the sum of the hit points falling in it (``acc``, so the
likelihood can use the mean hit position rather than the cell centre), the number of hits
``n`` and the number of beams that crossed or ended in it ``visits``. Occupancy is
``n / visits``; a cell never visited is unknown.

The report notes that copying every particle's map on resampling costs O(N M). Here a map is
a table of 8 x 8-cell tiles drawn from one shared pool, with a reference count per tile.
Resampling copies only the small tile tables; a particle that writes into a tile still
shared with others first copies that one tile (as gmapping copies the patches of its active
area). Unallocated tiles cost nothing, so the table can grow when the robot leaves it.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

TILE_SHIFT = 3
TILE = 1 << TILE_SHIFT
TILE_MASK = TILE - 1
FULLNESS = 0.1
"""gmapping's ``m_fullnessThreshold``: a cell is an obstacle when n / visits exceeds it."""

FloatArray = npt.NDArray[np.float64]
Int8Array = npt.NDArray[np.int8]
IntArray = npt.NDArray[np.int32]


@njit(cache=True, nogil=True, inline="always")
def _alloc_tile(
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    refcount: IntArray,
    free: IntArray,
    state: npt.NDArray[np.int64],
    source: int,
) -> int:
    """Take a tile from the free list (or the pool's end), zeroed or copied from ``source``."""
    if state[0] > 0:
        state[0] -= 1
        t = int(free[state[0]])
    else:
        t = int(state[1])
        state[1] += 1
    if source >= 0:
        acc[t] = acc[source]
        cnt[t] = cnt[source]
    else:
        acc[t] = 0.0
        cnt[t] = 0
    refcount[t] = 1
    return t


@njit(cache=True, nogil=True, inline="always")
def _writable_tile(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    refcount: IntArray,
    free: IntArray,
    state: npt.NDArray[np.int64],
    ty: int,
    tx: int,
) -> int:
    """The tile at (ty, tx) owned by this particle alone, copying a shared one first."""
    t = int(table[ty, tx])
    if t < 0:
        t = _alloc_tile(acc, cnt, refcount, free, state, -1)
        table[ty, tx] = t
    elif refcount[t] > 1:
        refcount[t] -= 1
        t = _alloc_tile(acc, cnt, refcount, free, state, t)
        table[ty, tx] = t
    return t


@njit(cache=True, nogil=True)
def register_scan(
    table: IntArray,
    acc: npt.NDArray[np.float32],
    cnt: IntArray,
    refcount: IntArray,
    free: IntArray,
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

    With ``trace_free`` (gmapping's generateMap, used for the published map) every cell on
    the Bresenham line from the laser to the endpoint gets a visit, and the endpoint cell
    also a hit (and the hit point) unless the beam was cut at ``max_urange``; beams of 0 or
    beyond ``max_range`` are skipped. Without it (the particles' own maps, as slam_gmapping
    runs the filter) only endpoints within ``max_urange`` are recorded, as hits.
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * laser[0] - s * laser[1]
    ly = pose[1] + s * laser[0] + c * laser[1]
    ny = table.shape[0] * TILE
    nx = table.shape[1] * TILE
    x0 = math.floor((lx - ox) / delta)
    y0 = math.floor((ly - oy) / delta)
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
        if not trace_free:
            if 0 <= x1 < nx and 0 <= y1 < ny:
                t = _writable_tile(
                    table, acc, cnt, refcount, free, state, y1 >> TILE_SHIFT, x1 >> TILE_SHIFT
                )
                cy, cx = y1 & TILE_MASK, x1 & TILE_MASK
                cnt[t, cy, cx, 0] += 1
                cnt[t, cy, cx, 1] += 1
                acc[t, cy, cx, 0] += hx
                acc[t, cy, cx, 1] += hy
                updated += 1
            continue
        dx, dy = abs(x1 - x0), abs(y1 - y0)
        sx = 1 if x1 > x0 else -1
        sy = 1 if y1 > y0 else -1
        err = dx - dy
        x, y = x0, y0
        while True:
            last = x == x1 and y == y1
            if 0 <= x < nx and 0 <= y < ny:
                t = _writable_tile(
                    table, acc, cnt, refcount, free, state, y >> TILE_SHIFT, x >> TILE_SHIFT
                )
                cy, cx = y & TILE_MASK, x & TILE_MASK
                cnt[t, cy, cx, 1] += 1
                if last and not cropped:
                    cnt[t, cy, cx, 0] += 1
                    acc[t, cy, cx, 0] += hx
                    acc[t, cy, cx, 1] += hy
                updated += 1
            if last:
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
def occupancy_int8(table: IntArray, cnt: IntArray, occ_thresh: float, out: Int8Array) -> None:
    """ROS int8 cells: -1 never visited, 100 when n / visits > occ_thresh, else 0."""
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
        self.acc = np.zeros((cap, TILE, TILE, 2), np.float32)
        self.cnt = np.zeros((cap, TILE, TILE, 2), np.int32)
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
        for name in ("acc", "cnt"):
            old = getattr(self, name)
            grown = np.zeros((new_cap, *old.shape[1:]), old.dtype)
            grown[:used] = old[:used]
            setattr(self, name, grown)
        refcount = np.zeros(new_cap, np.int32)
        refcount[:used] = self.refcount[:used]
        free = np.zeros(new_cap, np.int32)
        free[: int(self.state[0])] = self.free[: int(self.state[0])]
        self.refcount, self.free = refcount, free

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
        particle: int,
        pose: FloatArray,
        laser: FloatArray,
        angles: FloatArray,
        ranges: FloatArray,
        max_range: float,
        max_urange: float,
        trace_free: bool,
    ) -> int:
        """Integrate a scan into one particle's grid, growing table and pool as needed."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        lx = pose[0] + c * laser[0] - s * laser[1]
        ly = pose[1] + s * laser[0] + c * laser[1]
        ok = (ranges > 0.0) & (ranges <= max_range)
        d = np.minimum(ranges[ok], max_urange)
        phi = pose[2] + angles[ok]
        xs = np.append(lx + d * np.cos(phi), lx)
        ys = np.append(ly + d * np.sin(phi), ly)
        margin = 2 * self.delta
        box = (xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin)
        self.ensure_covers(*box)
        span = TILE * self.delta
        per_beam = math.ceil(max_urange / span) + 2 if trace_free else 1
        self.reserve(min(self.tiles_in_box(*box), int(ok.sum()) * per_beam + 1))
        return int(
            register_scan(
                self.tables[particle],
                self.acc,
                self.cnt,
                self.refcount,
                self.free,
                self.state,
                self.ox,
                self.oy,
                self.delta,
                np.ascontiguousarray(pose, np.float64),
                np.ascontiguousarray(laser, np.float64),
                np.ascontiguousarray(angles, np.float64),
                np.ascontiguousarray(ranges, np.float64),
                max_range,
                max_urange,
                trace_free,
            )
        )

    def resample(self, indices: npt.NDArray[np.intp]) -> None:
        """Particle i becomes a copy of old particle ``indices[i]``: tables only, tiles shared."""
        self.tables = np.ascontiguousarray(self.tables[indices])
        used = int(self.state[1])
        held = self.tables[self.tables >= 0]
        counts = np.bincount(held, minlength=used).astype(np.int32)
        self.refcount[:used] = counts[:used]
        unused = np.flatnonzero(counts[:used] == 0).astype(np.int32)
        self.free[: unused.shape[0]] = unused
        self.state[0] = unused.shape[0]

    def counts(self, particle: int) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float32]]:
        """Dense ``(n, visits)`` counts ``[H, W, 2]`` and hit sums ``[H, W, 2]`` (for tests)."""
        h, w = self.shape
        cnt = np.zeros((h, w, 2), np.int32)
        acc = np.zeros((h, w, 2), np.float32)
        table = self.tables[particle]
        for ty, tx in zip(*np.nonzero(table >= 0), strict=True):
            t = table[ty, tx]
            sl = (slice(ty * TILE, (ty + 1) * TILE), slice(tx * TILE, (tx + 1) * TILE))
            cnt[sl] = self.cnt[t]
            acc[sl] = self.acc[t]
        return cnt, acc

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
    acc: FloatArray,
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
    """Plain-Python :func:`register_scan` on dense ``[H, W, 2]`` arrays."""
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
                acc[y, x, 0] += hx
                acc[y, x, 1] += hy
