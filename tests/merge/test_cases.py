"""Merge cases: the kernels that make them against their references, and a building's
cases from a CARMEN log end to end (log -> reference map -> case folders -> merge)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from robotd.merge.buildings import Building, accumulate_scans, accumulate_scans_py
from robotd.merge.cases import WINDOW_M, building_cases, load_cases, write_case
from robotd.merge.evidence import rotation_images, rotation_images_py
from robotd.merge.grid import FREE, OCC
from robotd.merge.params import MergeParams
from robotd.merge.synthetic import hall, observe, observe_py, robot_map, room, symmetric_room
from robotd.merge.verify import merge


@pytest.mark.parametrize("world", ["room", "square"])
def test_ray_casting_matches_reference(world: str) -> None:
    w = room(True) if world == "room" else symmetric_room(4, ((0.4, 0.3, 0.3, 0.2),), half_side=4.0)
    poses = [(1.5, 0.2), (-0.4, 1.9)]
    assert np.array_equal(observe(w, poses, 4.0, 360), observe_py(w, poses, 4.0, 360))


def test_range_noise_thickens_walls_without_moving_them() -> None:
    w = symmetric_room(4, half_side=4.0)
    poses = [(1.5, 0.0), (0.0, 1.5)]
    clean = observe(w, poses)
    noisy = observe(w, poses, noise=np.random.default_rng(1).normal(0.0, 0.02, (2, 720)))
    # most wall cells are still seen where they are, a few more beside them
    assert np.count_nonzero((clean == OCC) & (noisy == OCC)) > 0.7 * np.count_nonzero(clean == OCC)
    assert np.count_nonzero(noisy == OCC) > np.count_nonzero(clean == OCC)


@pytest.mark.parametrize("angle_deg", [90.0, 120.0, 180.0, -45.0])
def test_rotation_images_match_reference(angle_deg: float) -> None:
    m = robot_map(
        symmetric_room(4, ((0.4, 0.3, 0.3, 0.2),), half_side=4.0), 0.0, 45.0, 1.8, 0.0, "r"
    )
    a = math.radians(angle_deg)
    cx, cy = m.center_cells()
    occ = m.occupied_offsets()
    got = rotation_images(
        occ, m.codes, cx, cy, 1.0 / m.resolution, 3, math.cos(a), math.sin(a), 1, True
    )
    ref = rotation_images_py(m, a, 3)
    # float rounding at a cell border may put an image in the neighbouring cell
    assert np.count_nonzero(got != ref) <= 2
    assert np.count_nonzero(got) > 30


def test_scan_accumulation_matches_reference() -> None:
    rng = np.random.default_rng(3)
    poses = np.column_stack(
        (rng.uniform(0.5, 1.5, 4), rng.uniform(0.5, 1.5, 4), rng.uniform(-3, 3, 4))
    )
    angles = np.tile(np.radians(np.arange(-90.0, 91.0, 3.0)), (4, 1))
    ranges = rng.uniform(0.1, 1.6, angles.shape)
    ranges[0, :5] = 81.83  # no-return codes
    args = (poses, angles, ranges, 0.0, 0.0, 40, 0.05, 1.2, 30.0)
    hits, passes = accumulate_scans(*args)
    ref_hits, ref_passes = accumulate_scans_py(*args)
    assert np.array_equal(hits, ref_hits)
    assert np.array_equal(passes, ref_passes)
    assert hits.sum() > 0


def write_log(path: Path) -> None:
    """A CARMEN log of a robot driving through an L-shaped building with a pillar and two
    boxes, scanning 361 beams over 180°: FLASER lines with the (corrected) laser pose."""
    outline = [(-4.0, -3.5), (7.0, -3.5), (7.0, 1.0), (3.0, 1.0), (3.0, 6.0), (-4.0, 6.0)]
    boxes = ((0.6, -0.4, 0.5, 0.3), (-1.2, 1.3, 0.3, 0.6), (2.2, 0.3, 0.8, 0.4),
             (-2.6, -0.8, 0.4, 1.2), (1.8, 3.2, 0.6, 0.6), (-2.0, 3.8, 1.0, 0.3))  # fmt: skip
    world = hall(outline, boxes, [(2.0, -2.0), (-1.0, -2.8)], 9.0)
    n, res = world.shape[0], 0.05
    lines = []
    path_xy = [(-2.5 + 0.25 * k, -2.0) for k in range(33)] + [
        (0.5, -2.0 + 0.25 * k) for k in range(28)
    ]
    for k, (x, y) in enumerate(path_xy):
        th = 0.4 * k
        beams = math.radians(-90.0) + math.radians(0.5) * np.arange(361)
        ranges = []
        for b in beams:
            d = 0.0
            while d < 20.0:
                col = math.floor(n / 2 + (x + d * math.cos(th + b)) / res)
                row = math.floor(n / 2 + (y + d * math.sin(th + b)) / res)
                if world[row, col]:
                    break
                d += 0.01
            ranges.append(d if d < 20.0 else 81.83)
        pose = f"{x:.4f} {y:.4f} {th:.5f}"
        lines.append(
            f"FLASER 361 {' '.join(f'{r:.3f}' for r in ranges)} {pose} {pose} {k:.2f} h {k:.2f}"
        )
    path.write_text("\n".join(lines) + "\n")


def test_building_cases_from_a_log_merge_correctly(tmp_path: Path) -> None:
    log = tmp_path / "lshape-corrected.log"
    write_log(log)
    building = Building.from_log(log)
    assert building.site == "lshape"
    window = building.window((0.5, 0.0), WINDOW_M)
    assert np.count_nonzero(window == OCC) > 300
    assert np.count_nonzero(window == FREE) > 5000
    cases = building_cases(building, seed=2, centres=1, robot_counts=(3,))
    assert len(cases) == 6  # one per arc level
    for case in cases:
        write_case(tmp_path / "cases", case)
    loaded = load_cases(tmp_path / "cases")
    assert [c.name for c in loaded] == sorted(c.name for c in cases)
    widest = next(c for c in loaded if c.truth["arc_level_deg"] == 60)
    assert widest.truth["label"] == "positive"
    out = merge(widest.maps, MergeParams())
    assert out.accepted, out.reason
    for name, want in widest.truth["rotations_deg"].items():
        got = math.degrees(out.rotations[name])
        assert abs((got - want + 180.0) % 360.0 - 180.0) <= 1.0
