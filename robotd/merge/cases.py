"""Merge cases like ``shared/merge-cases``: maps of robots circling a centre, with the truth.

A case is a folder of map_server maps ``rK.yaml`` + ``rK.pgm`` (with ``center``) and a
``truth.json`` that ``shared/tools/score_merge.py`` reads: the rotation of every map into
r0's frame about the centres, and a label (positive / negative / marginal). The maps are
ray-cast (:mod:`robotd.merge.synthetic`) from positions on each robot's circle over
±arc about its start, in a world that is

* a real building: the reference map of a corrected CARMEN log (``shared/datasets``,
  :mod:`robotd.merge.buildings`), about a centre chosen where the
  scene is not symmetric (its ROI's best self-similarity under rotation is low) and the
  robots' circles are free;
* a synthetic room: n-fold symmetric rooms, halls with the centre off their middle, with
  and without asymmetric objects; negative when nothing breaks the symmetry.

``python -m robotd.merge.cases OUT --seed S [--logs LOG...] [--rooms N]`` writes them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robotd.arrays import BoolArray, UInt8Array
from robotd.merge.buildings import Building
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.mapfile import read_map, write_map
from robotd.merge.similarity import Prepared, coarse_angles, omega, scan
from robotd.merge.synthetic import (
    RES,
    Box,
    arc_positions,
    hall,
    in_frame,
    observe,
    symmetric_room,
    world_codes,
)

ARC_LEVELS_DEG = (5, 10, 20, 30, 45, 60)
"""Half arcs each robot has covered about its start, as in the dev cases."""
CENTRE_ERRORS_M = (0.0, 0.03, 0.08)
"""Largest error of the declared centre, cycled over the arc levels."""
WINDOW_M = 9.0
"""Half side of the world about the centre: the largest circle plus the longest range."""
LIDAR_RAYS = 360
RANGE_SIGMA_M = 0.02
"""The simulated lidar: 360 beams, Gaussian range error."""
CLEARANCE_M = 0.1
"""Free space about every position of a robot's widest arc in a building."""
OVERLAP_MIN = 40
"""Common occupied cells that make two maps' overlap count for the positive label."""
OBJECT_CELLS_MIN = 3
"""Cells of the asymmetric objects every robot must see for a symmetric room's positive."""


@dataclass
class Case:
    """One merge case: maps in order r0, r1, ... and its truth.json."""

    name: str
    maps: list[GridMap]
    truth: dict[str, Any] = field(default_factory=dict)


# -- centres in a building -------------------------------------------------------------


def clear_of_walls(codes: UInt8Array, points: list[tuple[float, float]], clearance: float) -> bool:
    """Every point (metres about the window's middle) on known free space, no occupied or
    unknown cell within ``clearance``: where a robot could drive."""
    n = codes.shape[0]
    r = math.ceil(clearance / RES)
    for x, y in points:
        col, row = math.floor(n / 2 + x / RES), math.floor(n / 2 + y / RES)
        if row - r < 0 or col - r < 0 or row + r >= n or col + r >= n:
            return False
        if np.any(codes[row - r : row + r + 1, col - r : col + r + 1] != FREE):
            return False
    return True


def self_similarity(codes: UInt8Array, roi_size: float = 5.7) -> tuple[int, int, float]:
    """Occupied cells of the ROI and of the robots' disc (radius 2.5 m), and the best ω̃ of
    the ROI against itself turned by 20°..340°: how symmetric the scene is about the
    window's middle (a high value makes a rotation ambiguous for any method)."""
    half = codes.shape[0] / 2 * RES
    m = GridMap(codes, RES, (-half, -half), (0.0, 0.0))
    p = Prepared.of(m, roi_size)
    angles = coarse_angles(math.radians(1.0))
    angles = angles[(angles >= math.radians(20)) & (angles <= math.radians(340))]
    agr, dis = scan(p, p, angles)
    inner = int(np.count_nonzero(np.hypot(p.roi[:, 0], p.roi[:, 1]) <= 2.5))
    return len(p.roi), inner, float(np.max(omega(agr, dis)))


# -- the robots and their maps -----------------------------------------------------------


@dataclass(frozen=True)
class Robot:
    """A robot's circle, start and arc, its map frame and the error of its centre."""

    start_deg: float
    radius: float
    frame_deg: float
    max_range: float
    centre_error: tuple[float, float]


def draw_robots(
    rng: np.random.Generator,
    count: int,
    fits: Callable[[Robot], bool],
    radii: tuple[float, float] = (1.2, 2.5),
    tries: int = 60,
) -> list[Robot] | None:
    """Robots spread about the circle (120° apart for three, ~105° for two, equally for
    more), each with its own radius, range and frame, each drawn until ``fits`` accepts it
    (its circle is free); None if one never does. Centres are exact (:func:`scale_error`)."""
    first = float(rng.uniform(0.0, 360.0))
    spacing = 105.0 if count == 2 else 360.0 / count
    out = []
    for k in range(count):
        for _ in range(tries):
            r = Robot(
                (first + k * spacing + float(rng.uniform(-15.0, 15.0))) % 360.0,
                round(float(rng.uniform(*radii)), 1),
                float(rng.uniform(0.0, 360.0)),
                round(float(rng.uniform(4.0, 6.0)), 3),
                (0.0, 0.0),
            )
            if fits(r):
                out.append(r)
                break
        else:
            return None
    return out


def arc_poses(r: Robot, arc_deg: float) -> list[tuple[float, float]]:
    """Positions every 2° (at most 8 cm apart) over ±arc about the start."""
    step = min(2.0, math.degrees(0.08 / r.radius))
    n = 2 * math.ceil(arc_deg / step) + 1
    return arc_positions(r.start_deg, arc_deg, r.radius, n)


def seen_world(world: UInt8Array, r: Robot, arc_deg: float, rng: np.random.Generator) -> UInt8Array:
    """World-aligned codes one robot has seen with a 1° lidar whose ranges are off by
    RANGE_SIGMA_M (RPLidar: about 1 % of 2-3 m), which makes walls a cell or two thick and
    ragged, as in a SLAM map."""
    poses = arc_poses(r, arc_deg)
    noise = rng.normal(0.0, RANGE_SIGMA_M, (len(poses), LIDAR_RAYS))
    return observe(world, poses, r.max_range, LIDAR_RAYS, noise)


def as_map(seen: UInt8Array, r: Robot, name: str) -> GridMap:
    """What the robot saw, in its own frame (frame_deg brings it into the world) with the
    centre it declares (off by its centre error)."""
    half = seen.shape[0] / 2
    centre = (1.3 + r.centre_error[0], 0.9 + r.centre_error[1])
    origin = (1.3 - half * RES, 0.9 - half * RES)
    return GridMap(in_frame(seen, r.frame_deg), RES, origin, centre, 0.0, name).cropped()


def overlaps(seen: list[UInt8Array]) -> dict[str, int]:
    """Occupied cells two robots both saw (world frame), per pair."""
    out = {}
    for i in range(len(seen)):
        for j in range(i + 1, len(seen)):
            common = np.count_nonzero((seen[i] == OCC) & (seen[j] == OCC))
            out[f"r{i}-r{j}"] = int(common)
    return out


def connected(n: int, pairs: dict[str, int], minimum: int) -> bool:
    """Whether the pairs with at least ``minimum`` common cells join all n maps."""
    reach = {0}
    changed = True
    while changed:
        changed = False
        for key, v in pairs.items():
            i, j = (int(x[1:]) for x in key.split("-"))
            if v >= minimum and (i in reach) != (j in reach):
                reach |= {i, j}
                changed = True
    return len(reach) == n


def make_case(
    name: str,
    world: UInt8Array,
    robots: list[Robot],
    arc_deg: float,
    info: dict[str, Any],
    rng: np.random.Generator,
    objects: BoolArray | None = None,
) -> Case:
    """Render every robot's map and write the truth; ``objects`` marks the cells that
    break the world's symmetry (None: a world with no exact symmetry, a building)."""
    seen = [seen_world(world, r, arc_deg, rng) for r in robots]
    maps = [as_map(s, r, f"r{k}") for k, (s, r) in enumerate(zip(seen, robots, strict=True))]
    pairs = overlaps(seen)
    joined = connected(len(maps), pairs, OVERLAP_MIN)
    truth: dict[str, Any] = {
        "case": name,
        **info,
        "robots": [m.name for m in maps],
        "arc_level_deg": arc_deg,
        "rotations_deg": {
            f"r{k}": round((r.frame_deg - robots[0].frame_deg + 180.0) % 360.0 - 180.0, 4)
            for k, r in enumerate(robots)
            if k
        },
        "arcs": {
            f"r{k}": {
                "start_deg": round(r.start_deg, 2),
                "half_arc_deg": arc_deg,
                "radius_m": r.radius,
                "max_range_m": r.max_range,
            }
            for k, r in enumerate(robots)
        },
        "center_error_m": {
            f"r{k}": [round(e, 4) for e in r.centre_error] for k, r in enumerate(robots)
        },
        "overlap_common_occ_cells": pairs,
    }
    label, reason = "positive", "enough common structure"
    if objects is not None:
        seen_objects = {
            f"r{k}": int(np.count_nonzero((s == OCC) & objects)) for k, s in enumerate(seen)
        }
        truth["object_cells_seen"] = seen_objects
        if not objects.any():
            label, reason = "negative", "scene is exactly symmetric about the centre"
        elif min(seen_objects.values()) < OBJECT_CELLS_MIN:
            label = "marginal"
            reason = (
                f"some robot sees fewer than {OBJECT_CELLS_MIN} cells of the asymmetric objects"
            )
    if label == "positive" and not joined:
        label, reason = "marginal", f"the maps' overlaps of {OVERLAP_MIN} cells do not join them"
    truth["label"], truth["label_reason"] = label, reason
    return Case(name, maps, truth)


def arc_cases(
    prefix: str,
    world: UInt8Array,
    robots: list[Robot],
    info: dict[str, Any],
    rng: np.random.Generator,
    objects: BoolArray | None = None,
) -> list[Case]:
    """One case per arc level, the centre error cycling through :data:`CENTRE_ERRORS_M`."""
    out = []
    for k, arc in enumerate(ARC_LEVELS_DEG):
        err = CENTRE_ERRORS_M[k % len(CENTRE_ERRORS_M)]
        drawn = [scale_error(r, err, rng) for r in robots]
        out.append(make_case(f"{prefix}_a{arc:02d}", world, drawn, arc, info, rng, objects))
    return out


def scale_error(r: Robot, max_error: float, rng: np.random.Generator) -> Robot:
    e = max_error * math.sqrt(float(rng.uniform()))
    a = float(rng.uniform(0.0, 2.0 * math.pi))
    return Robot(
        r.start_deg, r.radius, r.frame_deg, r.max_range, (e * math.cos(a), e * math.sin(a))
    )


def building_cases(
    log: Building,
    seed: int,
    centres: int,
    robot_counts: tuple[int, ...] = (3, 2),
    avoid: list[tuple[float, float]] | None = None,
    max_self_sim: float = 0.3,
    tries: int = 400,
) -> list[Case]:
    """Cases about ``centres`` centres of one building, drawn from the log's poses (where
    its robot could drive) at least 4 m from each other and from ``avoid``; a centre is
    kept when its ROI holds enough structure, is not symmetric and every robot's circle
    is free over its widest arc."""
    rng = np.random.default_rng(seed)
    taken = list(avoid or [])
    out: list[Case] = []
    found = 0
    for _ in range(tries):
        if found == centres:
            break
        x, y, _th = log.poses[int(rng.integers(len(log.poses)))]
        if any(math.hypot(x - a, y - b) < 4.0 for a, b in taken):
            continue
        world = log.window((float(x), float(y)), WINDOW_M)
        roi_cells, inner, sim = self_similarity(world)
        if roi_cells < 250 or inner < 100 or sim > max_self_sim:
            continue

        def fits(r: Robot, world: UInt8Array = world) -> bool:
            return clear_of_walls(world, arc_poses(r, max(ARC_LEVELS_DEG)), CLEARANCE_M)

        robots_by_count = {}
        for count in robot_counts:
            robots = draw_robots(rng, count, fits)
            if robots is not None:
                robots_by_count[count] = robots
        if len(robots_by_count) < len(robot_counts):
            continue
        taken.append((float(x), float(y)))
        info = {
            "family": "real",
            "scene": log.site,
            "center_world": [round(float(x), 3), round(float(y), 3)],
            "centre_selection": {
                "roi_occupied_cells": roi_cells,
                "inner_occupied_cells": inner,
                "max_self_sim": round(sim, 3),
            },
        }
        for count, robots in robots_by_count.items():
            prefix = f"real_{log.site}_s{seed}c{found}_l{3 - count}"
            out.extend(arc_cases(prefix, world, robots, info, rng))
        found += 1
    return out


# -- synthetic rooms ----------------------------------------------------------------------

ROOM_OBJECTS: dict[str, tuple[Box, ...]] = {
    "none": (),
    "box": ((0.35, 0.45, 0.30, 0.22),),
    "box_chair": ((0.35, 0.45, 0.30, 0.22), (-0.5, -0.15, 0.4, 0.4)),
    "overturned": ((0.2, -0.55, 0.8, 0.45),),
}
"""Asymmetric objects of the synthetic rooms (boxes: centre x y, size w h)."""

HALL_OUTLINES: dict[str, list[tuple[float, float]]] = {
    "L": [(-3.0, -2.4), (6.5, -2.4), (6.5, 1.2), (2.6, 1.2), (2.6, 5.0), (-3.0, 5.0)],
    "trapezoid": [(-4.2, -3.1), (5.6, -3.1), (3.8, 3.9), (-2.9, 3.9)],
    "T": [
        (-6.0, 4.6),
        (6.5, 4.6),
        (6.5, 1.9),
        (2.7, 1.9),
        (2.7, -4.4),
        (-2.6, -4.4),
        (-2.6, 1.9),
        (-6.0, 1.9),
    ],
}
"""Halls whose middle is not the scene centre (the origin): an L, a trapezoid and a T
whose stem holds the circle."""


def room_world(kind: str, objects: str) -> tuple[BoolArray, BoolArray]:
    """A synthetic room with and without its asymmetric objects: ``sym2``/``sym3``/``sym4``
    (n-fold symmetric rooms) or ``hall_L``/``hall_trapezoid``/``hall_T`` (no symmetry,
    centre off the middle)."""
    boxes = ROOM_OBJECTS[objects]
    if kind.startswith("sym"):
        order = int(kind[3:])
        return symmetric_room(order, boxes, half_side=WINDOW_M), symmetric_room(
            order, half_side=WINDOW_M
        )
    outline = HALL_OUTLINES[kind[5:]]
    pillars = [(2.2, -1.3), (-1.9, 2.6)]
    return (
        hall(outline, boxes, pillars, half_side=WINDOW_M),
        hall(outline, (), pillars, half_side=WINDOW_M),
    )


def room_cases(kind: str, objects: str, robots: int, seed: int) -> list[Case]:
    """The arc levels of one room with ``robots`` robots. A symmetric room's cells that
    its objects add are what breaks the symmetry (the label depends on them); a hall has
    no symmetry and is labelled by overlap like a building."""
    rng = np.random.default_rng(seed)
    full, bare = room_world(kind, objects)
    world = world_codes(full)
    obj = (full & ~bare) if kind.startswith("sym") else None
    radius_range = (1.5, 2.1) if kind.startswith("sym") else (1.6, 2.5)

    def fits(r: Robot) -> bool:
        return clear_of_walls(world, arc_poses(r, max(ARC_LEVELS_DEG)), 0.3)

    drawn = draw_robots(rng, robots, fits, radius_range)
    if drawn is None:
        raise RuntimeError(f"no free circle in room {kind}")
    info = {
        "family": "symmetric" if kind.startswith("sym") else "hall",
        "scene": f"{kind}_{objects}",
    }
    return arc_cases(f"{kind}_{objects}_n{robots}_s{seed}", world, drawn, info, rng, obj)


ROOM_SETS = (
    ("sym2", 3), ("sym2", 2), ("sym3", 3), ("sym3", 2), ("sym4", 3), ("sym4", 2),
    ("hall_L", 4), ("hall_trapezoid", 4), ("hall_T", 3),
)  # fmt: skip
"""The synthetic rooms written by ``--rooms`` and their robot counts."""


# -- case folders -------------------------------------------------------------------------


def write_case(root: Path, case: Case) -> Path:
    folder = root / case.name
    folder.mkdir(parents=True, exist_ok=True)
    for m in case.maps:
        write_map(m, folder / f"{m.name}.yaml", "robot map (robotd.merge.cases)")
    (folder / "truth.json").write_text(json.dumps(case.truth, indent=1))
    return folder


def load_cases(root: Path) -> list[Case]:
    """Every case folder under ``root`` (sorted by name)."""
    out = []
    for t in sorted(root.glob("*/truth.json")):
        truth = json.loads(t.read_text())
        maps = [read_map(t.parent / f"{r}.yaml") for r in truth["robots"]]
        out.append(Case(t.parent.name, maps, truth))
    return out


def centres_in(folders: list[Path]) -> dict[str, list[tuple[float, float]]]:
    """Centres the building cases in these folders use, per site (new cases keep away)."""
    out: dict[str, list[tuple[float, float]]] = {}
    for t in (t for folder in folders for t in folder.glob("real_*/truth.json")):
        truth = json.loads(t.read_text())
        c = truth.get("center_world")
        if c is not None:
            out.setdefault(str(truth["scene"]), []).append((float(c[0]), float(c[1])))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m robotd.merge.cases", description=__doc__.split("\n")[0]
    )
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--logs", type=Path, nargs="*", default=[], help="corrected CARMEN logs")
    ap.add_argument("--centres", type=int, default=2, help="centres per building")
    ap.add_argument("--avoid", type=Path, nargs="*", default=[],
                    help="case folders whose building centres to keep away from")  # fmt: skip
    ap.add_argument("--rooms", action="store_true", help="also the synthetic rooms and halls")
    args = ap.parse_args(argv)
    avoid = centres_in(args.avoid)
    count = 0
    for path in args.logs:
        log = Building.from_log(path)
        cases = building_cases(log, args.seed, args.centres, avoid=avoid.get(log.site))
        for case in cases:
            write_case(args.out, case)
        count += len(cases)
        print(f"{log.site}: {len(cases)} cases", file=sys.stderr)
    if args.rooms:
        for kind, robots in ROOM_SETS:
            for objects in ROOM_OBJECTS:
                for case in room_cases(kind, objects, robots, args.seed):
                    write_case(args.out, case)
                    count += 1
        print("rooms written", file=sys.stderr)
    print(f"{count} cases in {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
