"""Synthetic maps for tests and benchmarks: the report's room seen by robots on a circle.

Ray-cast on a 5 cm grid; every map is expressed in its own frame, rotated about the centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap

RES = 0.05
BoolGrid = npt.NDArray[np.bool_]


Box = tuple[float, float, float, float]
"""An object: centre x, y and size w, h, metres about the scene centre."""

DEFAULT_OBJECTS: tuple[Box, ...] = ((-0.9, 0.55, 0.4, 0.3), (0.2, -0.9, 0.2, 0.6))
"""A small box and an overturned chair, off-centre (scene 3 + 4 of Table 3.1)."""


def room(objects: bool | Sequence[Box] = True, size: tuple[float, float] = (7.0, 6.0)) -> BoolGrid:
    """World occupancy of the report's room, centre at the grid centre: walls, two pillars
    symmetric about the centre, and objects (True: :data:`DEFAULT_OBJECTS`)."""
    n = 160
    occ = np.zeros((n, n), bool)
    c = n // 2
    hw, hh = round(size[0] / 2 / RES), round(size[1] / 2 / RES)
    occ[c - hh, c - hw : c + hw + 1] = True
    occ[c + hh, c - hw : c + hw + 1] = True
    occ[c - hh : c + hh + 1, c - hw] = True
    occ[c - hh : c + hh + 1, c + hw] = True
    for sx, sy in ((1, 1), (-1, -1)):  # pillars at (±1.5, ±1.0) m
        x, y = c + sx * 30, c + sy * 20
        occ[y - 3 : y + 4, x - 3 : x + 4] = True
    boxes = DEFAULT_OBJECTS if objects is True else () if objects is False else objects
    for bx, by, bw, bh in boxes:
        x0, x1 = round(c + (bx - bw / 2) / RES), round(c + (bx + bw / 2) / RES)
        y0, y1 = round(c + (by - bh / 2) / RES), round(c + (by + bh / 2) / RES)
        occ[y0:y1, x0:x1] = True
    return occ


def observe(
    world: BoolGrid, poses: list[tuple[float, float]], max_range: float = 4.5
) -> npt.NDArray[np.uint8]:
    """Codes seen from the given positions (metres about the centre): cells along each ray
    free up to the first occupied one, which is marked occupied."""
    n = world.shape[0]
    c = n / 2
    codes = np.full(world.shape, UNKNOWN, np.uint8)
    a = np.linspace(0, 2 * math.pi, 720, endpoint=False)[:, None]
    k = np.arange(int(max_range / (RES / 2)))[None, :] * (RES / 2)
    occ_seen = np.zeros(world.shape, bool)
    for px, py in poses:
        col = np.floor(c + (px + np.cos(a) * k) / RES).astype(int)
        row = np.floor(c + (py + np.sin(a) * k) / RES).astype(int)
        inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        col, row = np.where(inside, col, 0), np.where(inside, row, 0)
        hit = world[row, col] & inside
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), k.shape[1])
        before = (np.arange(k.shape[1])[None, :] < first[:, None]) & inside
        codes[row[before], col[before]] = FREE
        rays = np.nonzero(first < k.shape[1])[0]
        occ_seen[row[rays, first[rays]], col[rays, first[rays]]] = True
    codes[occ_seen] = OCC
    return codes


def robot_map(
    world: BoolGrid,
    start_deg: float,
    arc_deg: float,
    radius: float,
    frame_deg: float,
    name: str,
    center_error: tuple[float, float] = (0.0, 0.0),
) -> GridMap:
    """What a robot circling the centre sees over ±arc_deg about start_deg, expressed in a
    frame rotated by frame_deg about the centre (so frame_deg brings it into the world);
    the centre it declares is off by ``center_error`` (metres, its own frame)."""
    angles = np.radians(start_deg + np.linspace(-arc_deg, arc_deg, 7))
    seen = observe(world, [(radius * math.cos(a), radius * math.sin(a)) for a in angles])
    n = seen.shape[0]
    half = n / 2
    out = np.full(seen.shape, UNKNOWN, np.uint8)
    th = math.radians(frame_deg)
    cs, sn = math.cos(th), math.sin(th)
    rows, cols = np.mgrid[0:n, 0:n]
    # map cell p (in the robot frame) shows world point R(frame) p
    x, y = (cols + 0.5 - half) * RES, (rows + 0.5 - half) * RES
    wx, wy = cs * x - sn * y, sn * x + cs * y
    wc = np.floor(half + wx / RES).astype(int)
    wr = np.floor(half + wy / RES).astype(int)
    ok = (wc >= 0) & (wc < n) & (wr >= 0) & (wr < n)
    out[ok] = seen[wr[ok], wc[ok]]
    centre = (1.3 + center_error[0], 0.9 + center_error[1])
    return GridMap(out, RES, (1.3 - half * RES, 0.9 - half * RES), centre, 0.0, name)
