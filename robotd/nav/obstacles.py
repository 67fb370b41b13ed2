"""The obstacle guards of §3.2.2: the pretreated map (Fig. 3.6) and the lidar sector (Fig. 3.7).

Map guard: binarise the occupied cells, erode with a small square element to drop noise,
then inflate what is left by the robot's radius plus a margin. The inflation is stored as
each cell's distance to the nearest remaining obstacle (a dilation by a disc is the set
where that distance is within the radius), so that a robot already inside the inflated zone,
for instance after a bumper back-off, may still move *away* from the obstacle.

Lidar guard: another Turtlebot shows in a scan only as a few returns from its shafts; the
guard counts close returns in a sector around the motion direction and stops above a
threshold (the report ignored the shafts' geometry, and so do we).

The kernels are numba ``nogil`` functions, run off the event loop; ``*_reference`` are the
plain-Python versions the tests check them against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from robotd.arrays import BoolArray, Float32Array
from robotd.frames import Pose2D
from robotd.messages import OccupancyGrid, Scan
from robotd.nav.config import GuardsConfig


@njit(cache=True, nogil=True)
def erode_square(mask: BoolArray, size: int) -> BoolArray:
    """Binary erosion by a size×size square (anchored at its centre, top-left for even
    sizes); cells beyond the border count as free."""
    h, w = mask.shape
    out = np.zeros((h, w), dtype=np.bool_)
    lo = (size - 1) // 2
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            keep = True
            for dr in range(-lo, size - lo):
                rr = r + dr
                for dc in range(-lo, size - lo):
                    cc = c + dc
                    if rr < 0 or rr >= h or cc < 0 or cc >= w or not mask[rr, cc]:
                        keep = False
                        break
                if not keep:
                    break
            out[r, c] = keep
    return out


def erode_square_reference(mask: BoolArray, size: int) -> BoolArray:
    h, w = mask.shape
    lo = (size - 1) // 2
    padded = np.zeros((h + size, w + size), dtype=bool)
    padded[lo : lo + h, lo : lo + w] = mask
    out = np.ones((h, w), dtype=bool)
    for dr in range(size):
        for dc in range(size):
            out &= padded[dr : dr + h, dc : dc + w]
    return out & mask


@njit(cache=True, nogil=True)
def obstacle_distance(mask: BoolArray, radius_cells: float) -> Float32Array:
    """Distance (cells) from each cell to the nearest set cell of ``mask``, exact within
    ``radius_cells``; farther cells hold ``radius_cells + 1``."""
    h, w = mask.shape
    cap = np.float32(radius_cells + 1.0)
    out = np.full((h, w), cap, dtype=np.float32)
    reach = math.floor(radius_cells)
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            for dr in range(-reach, reach + 1):
                rr = r + dr
                if rr < 0 or rr >= h:
                    continue
                for dc in range(-reach, reach + 1):
                    cc = c + dc
                    if cc < 0 or cc >= w:
                        continue
                    dist = math.sqrt(dr * dr + dc * dc)
                    if dist <= radius_cells and dist < out[rr, cc]:
                        out[rr, cc] = dist
    return out


def obstacle_distance_reference(mask: BoolArray, radius_cells: float) -> Float32Array:
    h, w = mask.shape
    out = np.full((h, w), radius_cells + 1.0, dtype=np.float32)
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return out
    rr, cc = np.mgrid[0:h, 0:w]
    for r, c in zip(rows, cols, strict=True):
        dist = np.hypot(rr - r, cc - c)
        near = dist <= radius_cells
        out[near] = np.minimum(out[near], dist[near])
    return out


@dataclass(frozen=True, eq=False)
class InflatedMap:
    """The pretreated map of Fig. 3.6 (right), as clearances in metres."""

    version: int
    resolution: float
    origin: Pose2D
    clearance: Float32Array
    """Distance from each cell centre to the nearest kept obstacle cell, metres (capped)."""
    radius: float
    """Inflation radius: robot radius + margin, metres."""

    @property
    def inflated(self) -> BoolArray:
        mask: BoolArray = self.clearance <= self.radius
        return mask

    def clearance_at(self, x: float, y: float) -> float | None:
        """Clearance at a map point, or None outside the map."""
        gx, gy = (float(v) for v in self.origin.inverse().apply((x, y)))
        col, row = math.floor(gx / self.resolution), math.floor(gy / self.resolution)
        h, w = self.clearance.shape
        if not (0 <= row < h and 0 <= col < w):
            return None
        return float(self.clearance[row, col])


def pretreat(grid: OccupancyGrid, cfg: GuardsConfig) -> InflatedMap:
    """Binarise, erode, inflate (Fig. 3.6). CPU work: call it off the event loop."""
    occupied = np.ascontiguousarray(grid.data >= cfg.occupied_threshold)
    kept = erode_square(occupied, cfg.erode_cells) if cfg.erode_cells > 1 else occupied
    radius = cfg.robot_radius + cfg.margin
    radius_cells = radius / grid.resolution
    cells = obstacle_distance(kept, radius_cells)
    clearance = (cells * np.float32(grid.resolution)).astype(np.float32)
    return InflatedMap(grid.version, grid.resolution, grid.origin, clearance, radius)


def map_blocked(
    inflated: InflatedMap, base_in_map: Pose2D, direction: float, lookahead: float
) -> bool:
    """True when the robot moving along its x axis (``direction`` +1 forward, −1 backward)
    would enter an inflated cell within ``lookahead``. A robot already inside the zone is
    blocked only by cells of smaller clearance (it may back away, or slide along it)."""
    if direction == 0.0:
        return False
    here = inflated.clearance_at(base_in_map.x, base_in_map.y)
    step = inflated.resolution / 2.0
    n = max(1, math.ceil(max(lookahead, inflated.resolution) / step))
    sign = 1.0 if direction > 0.0 else -1.0
    for i in range(1, n + 1):
        ahead = base_in_map.apply((sign * i * step, 0.0))
        c = inflated.clearance_at(float(ahead[0]), float(ahead[1]))
        if c is None or c > inflated.radius:
            continue
        if here is None or here > inflated.radius or c < here:
            return True
    return False


def sector_mask(scan: Scan, heading: float, sector: float, max_range: float) -> BoolArray:
    """Valid returns closer than ``max_range`` within ±sector/2 of ``heading`` (base_link)."""
    off = np.abs((scan.angles - heading + math.pi) % (2.0 * math.pi) - math.pi)
    close: BoolArray = scan.valid & (scan.ranges < max_range) & (off <= sector / 2.0)
    return close


def sector_count(scan: Scan, heading: float, sector: float, max_range: float) -> int:
    """How many returns :func:`sector_mask` keeps."""
    return int(np.count_nonzero(sector_mask(scan, heading, sector, max_range)))


def lidar_blocked(scan: Scan, direction: float, cfg: GuardsConfig) -> int:
    """The number of close returns ahead of the motion if it reaches the threshold, else 0
    (Fig. 3.7: a Turtlebot shows as a few points from its shafts). Two sectors: the narrow
    one ahead out to ``sector_range``, and the whole half-plane ahead at ``flank_range``,
    where something beside the path would brush the base's side."""
    if direction == 0.0:
        return 0
    heading = 0.0 if direction > 0.0 else math.pi
    ahead = sector_count(scan, heading, math.radians(cfg.sector_deg), cfg.sector_range)
    flank = sector_count(scan, heading, math.radians(cfg.flank_deg), cfg.flank_range)
    n = max(ahead, flank)
    return n if n >= cfg.sector_min_points else 0


def blocking_points(scan: Scan, direction: float, cfg: GuardsConfig) -> npt.NDArray[np.float64]:
    """The returns either sector of :func:`lidar_blocked` counts, as (N, 2) base_link points:
    what the guard saw, for telling a known robot from an obstacle."""
    if direction == 0.0:
        return np.zeros((0, 2))
    heading = 0.0 if direction > 0.0 else math.pi
    mask = sector_mask(scan, heading, math.radians(cfg.sector_deg), cfg.sector_range)
    mask |= sector_mask(scan, heading, math.radians(cfg.flank_deg), cfg.flank_range)
    a, r = scan.angles[mask], scan.ranges[mask]
    return np.column_stack((r * np.cos(a), r * np.sin(a)))


SIDE_MIN = 0.1
"""Metres the returns must lie off the robot's own circle, on average, to name a side."""


def obstacle_side(points: npt.NDArray[np.float64], x: float, y: float) -> int:
    """Which side of the robot at (x, y) the returns ``points`` lie on, all in the centre
    frame: +1 outwards, −1 towards the centre, 0 about on its circle (straight ahead).
    Measured along the radius through the robot, so a return straight ahead on the tangent
    counts as on the circle."""
    d = math.hypot(x, y)
    if len(points) == 0 or d < 1e-9:
        return 0
    radial = ((points[:, 0] - x) * x + (points[:, 1] - y) * y) / d
    offset = float(np.mean(radial))
    if abs(offset) < SIDE_MIN:
        return 0
    return 1 if offset > 0.0 else -1


def motion_blocked(
    v: float,
    scan: Scan | None,
    now: float,
    inflated: InflatedMap | None,
    base_in_map: Pose2D | None,
    cfg: GuardsConfig,
) -> str:
    """Why moving along x at speed ``v`` must not go on (§3.2.2), or "" if it may: no scan
    recent enough to see by, close returns in the lidar's sectors ahead of the motion, or an
    inflated obstacle of the pretreated map within ``lookahead``. Turning in place (v = 0)
    is never blocked."""
    if v == 0.0:
        return ""
    direction = 1.0 if v > 0.0 else -1.0
    if scan is None or now - (scan.stamp + scan.scan_time) > cfg.scan_timeout_s:
        return "lidar: no recent scan"  # the age nav's stale_input uses: since the turn ended
    n = lidar_blocked(scan, direction, cfg)
    if n:
        return f"lidar: {n} returns within {cfg.sector_range:.2f} m ahead"
    if (
        inflated is not None
        and base_in_map is not None
        and map_blocked(inflated, base_in_map, direction, cfg.lookahead)
    ):
        return "map: obstacle ahead"
    return ""
