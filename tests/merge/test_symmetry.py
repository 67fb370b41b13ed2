"""Merging under any rotational symmetry: the scene's group read off the maps, every
symmetric rival beaten by the evidence margin (rooms with 90°, 120° and 180° symmetry)."""

from __future__ import annotations

import math

import pytest

from robotd.merge.cases import Case, room_cases
from robotd.merge.evidence import Evidence, symmetry_order
from robotd.merge.similarity import Prepared
from robotd.merge.verify import MergeParams, merge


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
