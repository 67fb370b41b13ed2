"""The merge's view of a map: three cell states, a resolution and the scene centre.

Merging (§3.3) only needs to know whether a cell is unknown, free or occupied; the ROS
occupancy values are reduced to those three codes once, here. Row 0 is the bottom row
(cells along +y), as in ``OccupancyGrid``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.arrays import FloatArray, UInt8Array
from robotd.messages import OccupancyGrid

UNKNOWN, FREE, OCC = 0, 1, 2
"""Cell codes of :attr:`GridMap.codes`."""


OCCUPIED_MIN = 65
"""ROS occupancy (0..100) above which a cell counts as occupied (map_server's 0.65)."""
FREE_MAX = 19
"""ROS occupancy at or below which a cell counts as free (map_server's 0.196)."""


@dataclass(frozen=True, eq=False)
class GridMap:
    """A three-state grid with the scene centre.

    ``origin`` is the map-frame position of cell (0, 0)'s lower-left corner and ``yaw`` the
    rotation of the grid's axes in the map frame (0 for every map_server or gmapping map);
    ``center`` is the scene centre in the map frame (metres).
    """

    codes: UInt8Array
    resolution: float
    origin: tuple[float, float]
    center: tuple[float, float]
    yaw: float = 0.0
    name: str = ""

    @property
    def height(self) -> int:
        return int(self.codes.shape[0])

    @property
    def width(self) -> int:
        return int(self.codes.shape[1])

    def center_cells(self) -> tuple[float, float]:
        """The centre in continuous grid coordinates (x column, y row; cell i spans [i, i+1))."""
        dx, dy = self.center[0] - self.origin[0], self.center[1] - self.origin[1]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return ((c * dx + s * dy) / self.resolution, (-s * dx + c * dy) / self.resolution)

    def occupied_offsets(self) -> FloatArray:
        """Occupied cell centres relative to the centre, metres, grid axes: (N, 2)."""
        # flat indices of a boolean vector: several times faster than a 2-D np.nonzero
        rows, cols = np.divmod(np.flatnonzero(self.codes.ravel() == OCC), self.width)
        cx, cy = self.center_cells()
        return np.column_stack(((cols + 0.5 - cx), (rows + 0.5 - cy))) * self.resolution

    def extent(self) -> float:
        """Distance from the centre to the farthest grid corner (metres)."""
        cx, cy = self.center_cells()
        xs = np.array([0.0, self.width, 0.0, self.width]) - cx
        ys = np.array([0.0, 0.0, self.height, self.height]) - cy
        return float(np.max(np.hypot(xs, ys))) * self.resolution

    def cropped(self, margin: int = 1) -> GridMap:
        """The same map trimmed to the bounding box of its known cells (plus ``margin``):
        SLAM grids are mostly unknown, and the merge's rasters scale with the extent."""
        known = self.codes != UNKNOWN
        rows = np.nonzero(known.any(axis=1))[0]
        cols = np.nonzero(known.any(axis=0))[0]
        if rows.size == 0:
            return self
        r0, r1 = max(int(rows[0]) - margin, 0), min(int(rows[-1]) + margin + 1, self.height)
        c0, c1 = max(int(cols[0]) - margin, 0), min(int(cols[-1]) + margin + 1, self.width)
        if (r0, r1, c0, c1) == (0, self.height, 0, self.width):
            return self
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = c0 * self.resolution, r0 * self.resolution
        origin = (self.origin[0] + c * dx - s * dy, self.origin[1] + s * dx + c * dy)
        codes = np.ascontiguousarray(self.codes[r0:r1, c0:c1])
        return GridMap(codes, self.resolution, origin, self.center, self.yaw, self.name)

    @classmethod
    def from_occupancy(
        cls, grid: OccupancyGrid, center: tuple[float, float], name: str = ""
    ) -> GridMap:
        """Reduce a ROS-convention grid (-1 unknown, 0..100) to the three codes.

        Raises ValueError for a grid no merge can use (a peer's map may be anything)."""
        data = np.asarray(grid.data)
        values = (grid.resolution, grid.origin.x, grid.origin.y, grid.origin.theta, *center)
        if not all(math.isfinite(v) for v in values) or grid.resolution <= 0.0:
            raise ValueError(f"map {name!r}: resolution, origin and centre must be finite")
        if data.ndim != 2 or data.size == 0:
            raise ValueError(f"map {name!r}: data must be a non-empty 2-D grid")
        codes = np.full(data.shape, UNKNOWN, np.uint8)
        codes[(data >= 0) & (data <= FREE_MAX)] = FREE
        codes[data >= OCCUPIED_MIN] = OCC
        return cls(
            codes,
            float(grid.resolution),
            (float(grid.origin.x), float(grid.origin.y)),
            (float(center[0]), float(center[1])),
            float(grid.origin.theta),
            name,
        )
