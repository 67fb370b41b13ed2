"""Synthetic maps for tests and benchmarks: rooms seen by robots on a circle about the centre.

A world is a square code grid (:data:`~robotd.merge.grid.UNKNOWN` / ``FREE`` / ``OCC``, or
a boolean occupancy) whose middle is the scene centre; rays are cast on it from positions on
the robots' circles (occupied stops a ray and is seen, unknown stops it unseen), and every
map is expressed in its own frame, rotated about the centre. Besides the report's room
(Fig. 3.12) there are rooms with any rotational symmetry about the centre (90°, 120°, ...)
and rooms whose centre is off their middle.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from robotd.arrays import BoolArray, FloatArray, UInt8Array
from robotd.merge.grid import FREE, OCC, UNKNOWN, GridMap

RES = 0.05
Point = tuple[float, float]


Box = tuple[float, float, float, float]
"""An object: centre x, y and size w, h, metres about the scene centre."""

DEFAULT_OBJECTS: tuple[Box, ...] = ((-0.9, 0.55, 0.4, 0.3), (0.2, -0.9, 0.2, 0.6))
"""A small box and an overturned chair, off-centre (scene 3 + 4 of Table 3.1)."""


def room(objects: bool | Sequence[Box] = True, size: tuple[float, float] = (7.0, 6.0)) -> BoolArray:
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


def rotate(p: Point, angle: float) -> Point:
    c, s = math.cos(angle), math.sin(angle)
    return (c * p[0] - s * p[1], s * p[0] + c * p[1])


def draw_polyline(occ: BoolArray, points: Sequence[Point], closed: bool = True) -> None:
    """Mark the cells a polyline (metres about the grid centre) passes through, sampled at
    a quarter cell, so that no ray slips between two marked cells."""
    n = occ.shape[0]
    pts = [*points, points[0]] if closed else list(points)
    for (x0, y0), (x1, y1) in itertools.pairwise(pts):
        k = max(int(math.hypot(x1 - x0, y1 - y0) / (RES / 4)), 1)
        t = np.linspace(0.0, 1.0, k + 1)
        col = np.floor(n / 2 + (x0 + t * (x1 - x0)) / RES).astype(int)
        row = np.floor(n / 2 + (y0 + t * (y1 - y0)) / RES).astype(int)
        ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        occ[row[ok], col[ok]] = True
        # 4-connected: a diagonal step also marks the cell beside it
        occ[row[ok][1:], col[ok][:-1]] = True


def draw_box(occ: BoolArray, center: Point, size: Point, angle: float = 0.0) -> None:
    """The outline of a rotated rectangle (what a lidar sees of a box)."""
    hx, hy = size[0] / 2, size[1] / 2
    corners = [rotate(p, angle) for p in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    draw_polyline(occ, [(center[0] + x, center[1] + y) for x, y in corners])


def regular_polygon(sides: int, circumradius: float, phase: float = 0.0) -> list[Point]:
    return [rotate((circumradius, 0.0), phase + 2.0 * math.pi * k / sides) for k in range(sides)]


def symmetric_room(
    order: int,
    objects: Sequence[Box] = (),
    *,
    walls: Sequence[Point] | None = None,
    pillar: Point = (2.4, 1.0),
    pillar_size: float = 0.35,
    half_side: float = 8.0,
) -> BoolArray:
    """A room whose walls and pillars have ``order``-fold rotational symmetry about the
    centre, plus asymmetric ``objects`` (boxes). The pillars are ``order`` copies of one
    off-axis pillar turned by 360°/order, so the room has no more symmetry than that: a
    square room with four pillars is symmetric under 90° and nothing less, a hexagonal
    room with three is 120°-symmetric. ``walls`` default to a regular polygon with
    ``order`` sides (a 7 x 6 m rectangle for order 2, a square for 4), circumradius about 4 m.
    """
    n = round(2 * half_side / RES)
    occ = np.zeros((n, n), bool)
    if walls is None:
        if order == 2:
            walls = [(-3.5, -3.0), (3.5, -3.0), (3.5, 3.0), (-3.5, 3.0)]
        else:
            sides = order if order >= 3 else 4
            walls = regular_polygon(sides, 3.5 / math.cos(math.pi / sides), math.pi / sides)
    draw_polyline(occ, walls)
    for k in range(order):
        c = rotate(pillar, 2.0 * math.pi * k / order)
        draw_box(occ, c, (pillar_size, pillar_size), 2.0 * math.pi * k / order)
    for bx, by, bw, bh in objects:
        draw_box(occ, (bx, by), (bw, bh))
    return occ


def hall(
    outline: Sequence[Point],
    objects: Sequence[Box] = (),
    pillars: Sequence[Point] = (),
    half_side: float = 9.0,
) -> BoolArray:
    """A room of any outline (metres about the scene centre, which need not be its middle),
    with square pillars and box objects."""
    n = round(2 * half_side / RES)
    occ = np.zeros((n, n), bool)
    draw_polyline(occ, outline)
    for p in pillars:
        draw_box(occ, p, (0.35, 0.35))
    for bx, by, bw, bh in objects:
        draw_box(occ, (bx, by), (bw, bh))
    return occ


OCCUPIED_RATIO = 0.25
"""A robot's map cell is occupied when a quarter of the beams that reached it ended there
(gmapping's occupancy threshold)."""


@njit(cache=True, nogil=True)
def cast_rays(
    world: UInt8Array,
    poses: FloatArray,
    max_range: float,
    n_rays: int,
    res: float,
    noise: FloatArray,
) -> UInt8Array:
    """Codes seen from the positions ``poses`` (metres about the grid centre) along
    ``n_rays`` rays each, sampled every half cell: a ray that meets an occupied world cell
    returns its distance plus ``noise[pose, ray]`` (metres), the cells before that range
    are passed and the one there is hit; an unknown world cell stops a ray unseen, one
    that meets nothing passes up to ``max_range``. A cell is occupied when at least
    OCCUPIED_RATIO of the beams reaching it hit it, free when beams only passed."""
    n = world.shape[0]
    c = n / 2.0
    step = res / 2.0
    steps = int(max_range / step)
    hits = np.zeros(world.shape, np.int32)
    passes = np.zeros(world.shape, np.int32)
    for p in range(poses.shape[0]):
        x0, y0 = poses[p, 0], poses[p, 1]
        for r in range(n_rays):
            a = 2.0 * math.pi * r / n_rays
            dx, dy = math.cos(a), math.sin(a)
            end = steps
            returned = False
            for k in range(steps):
                col = math.floor(c + (x0 + dx * k * step) / res)
                row = math.floor(c + (y0 + dy * k * step) / res)
                if row < 0 or col < 0 or row >= n or col >= n:
                    end = k
                    break
                v = world[row, col]
                if v != FREE:
                    end = k
                    returned = v == OCC
                    break
            rng = end * step + (noise[p, r] if returned else 0.0)
            last_row, last_col = -1, -1
            for k in range(max(int(rng / step), 0)):
                col = math.floor(c + (x0 + dx * k * step) / res)
                row = math.floor(c + (y0 + dy * k * step) / res)
                if (row != last_row or col != last_col) and 0 <= row < n and 0 <= col < n:
                    passes[row, col] += 1
                last_row, last_col = row, col
            if returned:
                col = math.floor(c + (x0 + dx * rng) / res)
                row = math.floor(c + (y0 + dy * rng) / res)
                if 0 <= row < n and 0 <= col < n:
                    hits[row, col] += 1
                    if row == last_row and col == last_col:
                        passes[row, col] -= 1
    out = np.zeros(world.shape, np.uint8)
    for i in range(n):
        for j in range(n):
            if hits[i, j] > 0 and hits[i, j] >= OCCUPIED_RATIO * (hits[i, j] + passes[i, j]):
                out[i, j] = OCC
            elif passes[i, j] > 0:
                out[i, j] = FREE
    return out


def world_codes(world: BoolArray | UInt8Array) -> UInt8Array:
    """A boolean occupancy as codes (free where not occupied); codes as they are."""
    if world.dtype == np.bool_:
        return np.where(world, OCC, FREE).astype(np.uint8)
    return np.ascontiguousarray(world, np.uint8)


def observe(
    world: BoolArray | UInt8Array,
    poses: Sequence[Point],
    max_range: float = 4.5,
    n_rays: int = 720,
    noise: FloatArray | None = None,
) -> UInt8Array:
    """Codes seen from the given positions (metres about the centre) by :func:`cast_rays`;
    ``noise``: range errors per position and ray (none by default)."""
    pts = np.asarray(poses, np.float64).reshape(-1, 2)
    if noise is None:
        noise = np.zeros((len(pts), n_rays))
    return cast_rays(world_codes(world), pts, max_range, n_rays, RES, noise)


def observe_py(
    world: BoolArray, poses: Sequence[Point], max_range: float = 4.5, n_rays: int = 720
) -> UInt8Array:
    """Numpy reference of :func:`observe` without range noise on a boolean world: cells
    along each ray free up to the first occupied one, which is marked occupied."""
    n = world.shape[0]
    c = n / 2
    codes = np.full(world.shape, UNKNOWN, np.uint8)
    a = (2.0 * math.pi * np.arange(n_rays) / n_rays)[:, None]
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


def arc_positions(start_deg: float, arc_deg: float, radius: float, n: int) -> list[Point]:
    angles = np.radians(start_deg + np.linspace(-arc_deg, arc_deg, n))
    return [(radius * math.cos(a), radius * math.sin(a)) for a in angles]


def in_frame(seen: UInt8Array, frame_deg: float) -> UInt8Array:
    """A world-aligned code grid expressed in a frame rotated by frame_deg about its middle
    (nearest cell): map cell p shows world point R(frame) p."""
    n = seen.shape[0]
    half = n / 2
    th = math.radians(frame_deg)
    cs, sn = math.cos(th), math.sin(th)
    rows, cols = np.mgrid[0:n, 0:n]
    x, y = (cols + 0.5 - half) * RES, (rows + 0.5 - half) * RES
    wc = np.floor(half + (cs * x - sn * y) / RES).astype(int)
    wr = np.floor(half + (sn * x + cs * y) / RES).astype(int)
    ok = (wc >= 0) & (wc < n) & (wr >= 0) & (wr < n)
    out = np.full(seen.shape, UNKNOWN, np.uint8)
    out[ok] = seen[wr[ok], wc[ok]]
    return out


def robot_map(
    world: BoolArray | UInt8Array,
    start_deg: float,
    arc_deg: float,
    radius: float,
    frame_deg: float,
    name: str,
    center_error: tuple[float, float] = (0.0, 0.0),
    *,
    n_poses: int = 7,
    max_range: float = 4.5,
) -> GridMap:
    """What a robot circling the centre sees over ±arc_deg about start_deg (from
    ``n_poses`` positions), expressed in a frame rotated by frame_deg about the centre (so
    frame_deg brings it into the world); the centre it declares is off by
    ``center_error`` (metres, its own frame)."""
    seen = observe(world, arc_positions(start_deg, arc_deg, radius, n_poses), max_range)
    half = seen.shape[0] / 2
    centre = (1.3 + center_error[0], 0.9 + center_error[1])
    origin = (1.3 - half * RES, 0.9 - half * RES)
    return GridMap(in_frame(seen, frame_deg), RES, origin, centre, 0.0, name).cropped()


def fleet_maps(n: int, seed: int, arc_deg: float = 30.0) -> tuple[list[GridMap], list[float]]:
    """n robots spread evenly on a 2 m circle in the report's room, each over ±arc_deg, each
    map frame turned at random (named r00, r01 ...); and those frame angles (degrees): the
    rotation of map k into map 0 is frame_k - frame_0."""
    rng = np.random.default_rng(seed)
    frames = [float(rng.uniform(-180.0, 180.0)) for _ in range(n)]
    w = room(True)
    maps = [robot_map(w, 360.0 * k / n, arc_deg, 2.0, frames[k], f"r{k:02d}") for k in range(n)]
    return maps, frames


def fleet_in_view(
    world: BoolArray,
    frames: Sequence[float],
    radius: float = 1.5,
    arc_deg: float = 10.0,
    first_deg: float = 90.0,
    body: float = 0.12,
) -> list[GridMap]:
    """Maps of robots spread evenly on one circle, each seeing the *others* as it drives
    ±arc_deg about its start (as a real lidar does: their bodies, here ``body`` square at
    a few places along their arcs) and its own place free; map k in frame ``frames[k]``
    (degrees, into the world), centres exact. In a symmetric room the robots are then the
    only asymmetric cells, and every map shows them the same way round."""
    n = len(frames)
    maps = []
    for k in range(n):
        seen_world = world.copy()
        for j in range(n):
            if j != k:
                for p in arc_positions(first_deg + 360.0 * j / n, arc_deg, radius, 3):
                    draw_box(seen_world, p, (body, body))
        seen = observe(seen_world, arc_positions(first_deg + 360.0 * k / n, arc_deg, radius, 5))
        half = seen.shape[0] / 2 * RES
        m = GridMap(in_frame(seen, frames[k]), RES, (-half, -half), (0.0, 0.0), 0.0, f"r{k}")
        maps.append(m.cropped())
    return maps
