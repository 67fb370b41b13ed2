"""Merging under any rotational symmetry: the scene's group read off the maps, every
symmetric rival beaten by the evidence margin (rooms with 90°, 120° and 180° symmetry)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robotd.merge.cases import Case, room_cases
from robotd.merge.evidence import (
    MAX_ORDER,
    ROBOT_BODY_M,
    Evidence,
    outside_band,
    symmetry_order,
    widen_band,
)
from robotd.merge.grid import GridMap
from robotd.merge.params import MergeParams
from robotd.merge.similarity import Prepared
from robotd.merge.synthetic import fleet_in_view, hall, regular_polygon, symmetric_room
from robotd.merge.verify import merge


def case(kind: str, objects: str, robots: int, seed: int, arc_deg: int) -> Case:
    return next(
        c for c in room_cases(kind, objects, robots, seed) if c.truth["arc_level_deg"] == arc_deg
    )


def worst_error_deg(c: Case, rotations: dict[str, float]) -> float:
    return max(
        abs((math.degrees(rotations[k]) - v + 180.0) % 360.0 - 180.0)
        for k, v in c.truth["rotations_deg"].items()
    )


@pytest.mark.parametrize(
    ("kind", "order"), [("sym2", 2), ("sym3", 6), ("sym4", 4), ("hall_L", 2), ("hall_T", 2)]
)
def test_symmetry_order_is_read_off_the_maps(kind: str, order: int) -> None:
    # 180° is always among the rivals, so a 120°-symmetric room has the group of order 6
    maps = case(kind, "box", 3, 1, 30).maps
    ev = [Evidence(m, Prepared.of(m, 5.7).occ, 2, 3) for m in maps]
    assert symmetry_order(ev, MergeParams().symmetry_min) == order


@pytest.mark.parametrize(
    "spec",
    [("sym4", "box", 2, 3, 10), ("sym4", "overturned", 3, 5, 20), ("sym3", "overturned", 2, 5, 20)],
)
def test_symmetric_rival_is_not_accepted(spec: tuple[str, str, int, int, int]) -> None:
    # accepted 90° / 120° off while only the 180° flip was checked
    c = case(*spec)
    out = merge(c.maps, MergeParams())
    assert not out.accepted or worst_error_deg(c, out.rotations) <= 2.0, out


@pytest.mark.parametrize("kind", ["sym3", "sym4"])
@pytest.mark.parametrize("robots", [2, 3])
def test_n_fold_room_merges_with_objects_and_never_without(kind: str, robots: int) -> None:
    with_objects = case(kind, "box_chair", robots, 1, 45)
    out = merge(with_objects.maps, MergeParams())
    assert out.accepted, out.reason
    assert worst_error_deg(with_objects, out.rotations) <= 0.5
    bare = case(kind, "none", robots, 1, 45)
    out = merge(bare.maps, MergeParams())
    assert not out.accepted
    assert "ambiguity" in out.reason


HEXAGON = regular_polygon(6, 4.0)
"""The walls of a hexagonal room (with three pillars: 120° symmetric, as the sim's
hexagon_120 scene)."""


def fleet_error_deg(rotations: dict[str, float], frames: list[float]) -> float:
    return max(
        abs((math.degrees(rotations[f"r{k}"]) - (frames[k] - frames[0]) + 180.0) % 360.0 - 180.0)
        for k in range(1, len(frames))
    )


@pytest.mark.parametrize(("order", "robots"), [(3, 3), (4, 4), (2, 2)])
def test_robots_seen_on_the_circle_break_no_symmetry(order: int, robots: int) -> None:
    # each robot's map shows the others on the circle and its own place free: the rotation
    # laying one robot's place on another's explains them best (sim: hexagon_120-3r had
    # 12 of 12 accepts wrong); in the robot band they are no evidence
    walls = HEXAGON if order == 3 else None
    world = symmetric_room(order, walls=walls, pillar=(2.25, 1.3))
    frames = [float(f) for f in np.random.default_rng(order).uniform(-180.0, 180.0, robots)]
    maps = fleet_in_view(world, frames)
    blind = merge(maps, MergeParams())
    assert blind.accepted  # the fault
    assert fleet_error_deg(blind.rotations, frames) > 2.0
    out = merge(maps, MergeParams(), widen_band(None, 1.5))
    assert not out.accepted
    assert "ambiguity" in out.reason


@pytest.mark.parametrize("robots", [2, 3])
def test_a_static_object_off_the_band_still_breaks_the_symmetry(robots: int) -> None:
    world = symmetric_room(3, [(0.5, -0.45, 0.4, 0.3)], walls=HEXAGON, pillar=(2.25, 1.3))
    frames = [float(f) for f in np.random.default_rng(robots).uniform(-180.0, 180.0, robots)]
    out = merge(fleet_in_view(world, frames), MergeParams(), widen_band(None, 1.5))
    assert out.accepted, out.reason
    assert fleet_error_deg(out.rotations, frames) <= 0.5


def test_robot_band_holds_every_robot_and_its_body() -> None:
    band = None
    for d in (1.5, 1.4, 1.9):
        band = widen_band(band, d)
    assert band == pytest.approx((1.4 - ROBOT_BODY_M, 1.9 + ROBOT_BODY_M))
    assert widen_band(None, 0.1) == pytest.approx((0.0, 0.1 + ROBOT_BODY_M))
    pts = np.array([[1.0, 0.0], [0.0, 1.6], [-2.0, -1.8], [2.0, 0.0]])
    assert outside_band(pts, band).tolist() == [True, False, True, False]
    assert outside_band(pts, None).all()


def round_room(pillar: tuple[float, float], size: float) -> np.ndarray:
    """A round room 3 m in radius (its walls fit at every angle) with one square pillar."""
    return hall(regular_polygon(90, 3.0), [(*pillar, size, size)])


@pytest.mark.parametrize(("pillar", "seed"), [((0.3, -2.5), 3), ((2.2, 0.6), 4)])
def test_a_round_rooms_merge_off_by_a_few_degrees_is_refused(
    pillar: tuple[float, float], seed: int
) -> None:
    # one pillar is all that pins the rotation; its few cells let a merge 4-5° off beat
    # every 30° rival (round_small in the sim: 11° off), not the map turned back by 9°
    frames = [float(f) for f in np.random.default_rng(seed).uniform(-180.0, 180.0, 2)]
    maps = fleet_in_view(round_room(pillar, 0.15), frames, arc_deg=20.0)
    band = widen_band(None, 1.5)
    blind = merge(maps, replace(MergeParams(), local_rivals=False), band)
    assert blind.accepted  # the fault
    assert fleet_error_deg(blind.rotations, frames) > 2.0
    out = merge(maps, MergeParams(), band)
    assert not out.accepted
    assert "turned" in out.reason


@pytest.mark.parametrize("robots", [2, 3])
def test_a_round_room_with_a_pillar_in_view_still_merges(robots: int) -> None:
    frames = [float(f) for f in np.random.default_rng(2).uniform(-180.0, 180.0, robots)]
    maps = fleet_in_view(round_room((0.3, -2.5), 0.15), frames, arc_deg=20.0)
    out = merge(maps, MergeParams(), widen_band(None, 1.5))
    assert out.accepted, out.reason
    assert fleet_error_deg(out.rotations, frames) <= 0.5


def round_hall_maps() -> tuple[list[GridMap], dict[str, float]]:
    """Six robots' maps of the tune scene round_hall (``robotd sim --suite
    round_hall-6r-s9``, the first robot's second map set, as bench/merge.py ``--sim`` reads
    them) and the true rotations into the first (degrees)."""
    data = np.load(Path(__file__).parent / "data" / "round_hall_six_maps.npz")
    names = [str(n) for n in data["names"]]
    maps = []
    for k, name in enumerate(names):
        res, ox, oy, cx, cy, yaw = (float(v) for v in data[f"meta{k}"])
        maps.append(GridMap(data[f"codes{k}"], res, (ox, oy), (cx, cy), yaw, name))
    return maps, dict(zip(names[1:], (float(v) for v in data["truth"]), strict=True))


def test_a_round_hall_off_its_centre_is_not_read_as_round_and_still_gets_the_check() -> None:
    """The circle's centre is 0.7 m from the round wall's: no turn about it maps the walls
    onto themselves, so the maps show no symmetry finer than 180°; but a turn plus the
    centre's shift (the translation search) does, and the merge of SLAM-drawn maps came out
    12° off. The local rivals are asked in every room."""
    maps, truth = round_hall_maps()
    ev = [Evidence(m, Prepared.of(m, 5.7).occ, 2, 3) for m in maps]
    assert symmetry_order(ev, MergeParams().symmetry_min) < MAX_ORDER
    blind = merge(maps, replace(MergeParams(), local_rivals=False))
    assert blind.accepted  # the fault
    off = max(abs((math.degrees(blind.rotations[k]) - v + 180.0) % 360.0 - 180.0)
              for k, v in truth.items())  # fmt: skip
    assert off > 2.0
    out = merge(maps, MergeParams())
    assert not out.accepted
    assert "turned" in out.reason
