"""The merge search for N robots (issue 18): a star and a chain of pairs instead of every
pair, and the symmetric variants climbed to beyond what can be enumerated."""

from __future__ import annotations

import math

import pytest

from robotd.merge.grid import GridMap
from robotd.merge.hypothesis import Hypothesis, verified_pairs
from robotd.merge.merger import EXHAUSTIVE_VARIANTS, POLISH_PASSES, Merger
from robotd.merge.params import MergeParams
from robotd.merge.synthetic import fleet_maps
from robotd.merge.verify import merge, verify_merge


def error_deg(rotations: dict[str, float], frames: list[float]) -> float:
    got = [math.degrees(rotations[f"r{k:02d}"]) for k in range(1, len(frames))]
    want = [f - frames[0] for f in frames[1:]]
    return max(abs((g - w + 180.0) % 360.0 - 180.0) for g, w in zip(got, want, strict=True))


@pytest.mark.parametrize("n", [3, 4, 8, 16, 32])
def test_the_pairs_are_a_sparse_set_in_which_every_map_closes_a_cycle(n: int) -> None:
    pairs = verified_pairs(n)
    assert len(pairs) == (3 if n == 3 else 2 * n - 3)
    assert len(set(pairs)) == len(pairs)
    for k in range(n):
        assert sum(k in p for p in pairs) >= 2  # no map hangs on one pair alone
    # every pair lies on a triangle of the set: its angle is checked by two others
    edges = set(pairs)
    for i, j in pairs:
        assert any(
            (min(i, m), max(i, m)) in edges and (min(j, m), max(j, m)) in edges
            for m in range(n)
            if m not in (i, j)
        )


@pytest.fixture(scope="module")
def eight() -> tuple[list[GridMap], list[float]]:
    return fleet_maps(8, 8)


@pytest.fixture(scope="module")
def sixteen() -> tuple[list[GridMap], list[float]]:
    return fleet_maps(16, 16)


def test_eight_robots_merge_searching_the_star_only(
    eight: tuple[list[GridMap], list[float]],
) -> None:
    maps, frames = eight
    out = merge(maps, MergeParams())
    assert out.accepted, out.reason
    assert error_deg(out.rotations, frames) <= 0.3
    assert out.scores["searched"] == 7  # n - 1 alignments, not n(n-1)/2 = 28
    assert out.scores["verified"] == 13  # 2n - 3 pairs


def test_sixteen_robots_climb_to_the_merge_and_refuse_a_turned_map(
    sixteen: tuple[list[GridMap], list[float]],
) -> None:
    maps, frames = sixteen
    assert 2 ** (len(maps) - 1) > EXHAUSTIVE_VARIANTS  # beyond enumeration: the climb
    out = merge(maps, MergeParams())
    assert out.accepted, out.reason
    assert error_deg(out.rotations, frames) <= 0.5
    assert set(out.scores) >= {"nu_min", "n_min", "pairs"}  # few scores for the wire
    assert len(out.scores) <= 16
    assert verify_merge(maps, out.rotations, MergeParams()).accepted
    turned = {**out.rotations, "r05": out.rotations["r05"] + math.pi}
    refused = verify_merge(maps, turned, MergeParams())
    assert not refused.accepted
    assert "ambiguity" in refused.reason


def test_a_map_weak_in_the_star_is_placed_through_the_chain() -> None:
    star = [0.0, 1.0, 9.0, 9.0, 4.0]
    link = [1.0, 1.0, 1.0]  # map k+1 is 1 rad from map k
    assert Merger.repaired(star, link, {2, 3}) == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert Merger.repaired(star, link, {1}) == [0.0, 8.0, 9.0, 9.0, 4.0]  # from map 2


def test_the_polish_skips_only_maps_whose_scans_would_not_change(
    sixteen: tuple[list[GridMap], list[float]],
) -> None:
    """Skipping settled maps is exact: the polish ends where passes over every map end."""
    maps, _ = sixteen
    params = MergeParams()
    m = Merger(maps, params)
    found = m.resolve_flips(m.hypotheses()[0])
    # every other map 1.5° off: their neighbours move as they come back
    off = [math.radians(1.5) * (k % 2) for k in range(len(maps))]
    h = Hypothesis(tuple(t + o for t, o in zip(found.thetas, off, strict=True)), "off")
    thetas = list(h.thetas)
    passes, done = 0, False
    while not done and passes < POLISH_PASSES:
        moved = m.polish_pass(thetas, [False] * len(thetas))
        done = all(abs(a - b) < 1.5 * params.fine_step for a, b in zip(moved, thetas, strict=True))
        thetas, passes = moved, passes + 1
    assert passes > 2  # the maps moved each other for a while
    polished = m.polish(h)
    assert polished.converged
    assert list(polished.thetas) == thetas
