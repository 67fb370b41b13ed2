"""Scene files: they load, they hold Table 3.1's eight set-ups, start poses and centre clicks."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robotd.frames import Pose2D
from robotd.sim.raycast import cast_rays, disc_clearance
from robotd.sim.scene import (
    Arc,
    Polyline,
    SceneError,
    clicked_centers,
    compile_scene,
    load_scene,
    robot_names,
    scene_from_json,
    scene_names,
    start_poses,
)
from robotd.sim.suite import library, select
from robotd.sim.truth import FREE, rasterize

EXPECTED = [
    "room",
    "one_chair",
    "small_box",
    "overturned_chair",
    "chair_and_box",
    "chair_and_box_symmetric",
    "two_chairs",
    "two_chairs_and_box",
]
EXTRA = ["dense"]


def test_the_eight_table_scenes_load_in_table_order() -> None:
    assert scene_names()[: len(EXPECTED)] == EXPECTED
    assert set(EXTRA) <= set(scene_names())
    for number, name in enumerate(EXPECTED, start=1):
        scene = load_scene(name)
        assert scene.table_scene == number
        assert scene.description


@pytest.mark.parametrize("name", EXPECTED + EXTRA)
def test_every_scene_has_the_room_and_its_pillars(name: str) -> None:
    geo = compile_scene(load_scene(name))
    assert geo.bounds == (-3.5, -3.0, 3.5, 3.0)
    assert {"wall", "pillar_1", "pillar_2"} <= set(geo.labels)
    # Objects stay clear of the robots' circle (1.5 m) by more than a body radius.
    walls_and_pillars = {geo.labels.index(x) for x in ("wall", "pillar_1", "pillar_2")}
    for x1, y1, x2, y2, label in geo.solid_segments:
        if int(label) not in walls_and_pillars:
            assert math.hypot(x1, y1) < 1.5 - 0.25
            assert math.hypot(x2, y2) < 1.5 - 0.25


def test_room_pillars_are_symmetric_about_the_centre() -> None:
    scene = load_scene("room")
    geo = compile_scene(scene)
    pts = geo.visible_segments[:, :4].reshape(-1, 2)
    mirrored = -pts
    for p in mirrored:
        assert np.min(np.linalg.norm(pts - p, axis=1)) < 1e-9


def test_chair_is_four_legs_and_a_post_over_a_solid_seat() -> None:
    geo = compile_scene(load_scene("one_chair"))
    chair = geo.labels.index("chair_1")
    legs = geo.visible_circles[geo.visible_circles[:, 3] == chair]
    assert len(legs) == 5
    assert sorted(legs[:, 2].tolist()) == [0.015] * 4 + [0.02]
    seat = geo.solid_segments[geo.solid_segments[:, 4] == chair]
    assert len(seat) == 4
    assert not np.any(geo.visible_segments[:, 4] == chair)


def test_symmetric_scene_is_symmetric_and_asymmetric_one_is_not() -> None:
    def centres(name: str) -> dict[str, np.ndarray]:
        scene = load_scene(name)
        return {p.label: np.array(p.center) for p in scene.primitives if hasattr(p, "center")}

    sym = centres("chair_and_box_symmetric")
    assert np.allclose(sym["chair_1"], -sym["box_1"])
    same_side = centres("chair_and_box")
    assert same_side["chair_1"][0] > 0
    assert same_side["box_1"][0] > 0


def test_bad_files_are_clear_errors(tmp_path: Path) -> None:
    (tmp_path / "typo.yaml").write_text("name: typo\nobjectz: []\n")
    with pytest.raises(SceneError, match="objectz"):
        load_scene("typo", tmp_path)
    (tmp_path / "loop.yaml").write_text("name: loop\nextends: loop\n")
    with pytest.raises(SceneError, match="loops"):
        load_scene("loop", tmp_path)
    (tmp_path / "bad.yaml").write_text(
        "name: bad\nobjects: [{type: circle, label: c, center: [0, 0], radius: -1}]\n"
    )
    with pytest.raises(SceneError, match="radius"):
        load_scene("bad", tmp_path)
    with pytest.raises(SceneError, match="no such"):
        load_scene("missing", tmp_path)


@given(st.integers(1, 12), st.floats(0.5, 3.0), st.floats(-180, 180))
def test_start_poses_are_equally_spaced_and_tangential(n: int, radius: float, first: float) -> None:
    centre = (0.3, -0.2)
    poses = start_poses(centre, n, radius, first)
    angles = []
    for pose in poses:
        dx, dy = pose.x - centre[0], pose.y - centre[1]
        assert math.hypot(dx, dy) == pytest.approx(radius)
        angles.append(math.atan2(dy, dx))
        # The centre lies on the robot's left: y > 0, x = 0 in base_link.
        c = pose.inverse().apply(np.array(centre))
        assert c[0] == pytest.approx(0.0, abs=1e-9)
        assert c[1] == pytest.approx(radius)
    assert math.cos(angles[0] - math.radians(first)) == pytest.approx(1.0)
    steps = np.diff(angles) % (2 * math.pi)
    assert np.allclose(steps, 2 * math.pi / n)


def test_default_start_is_three_robots_120_degrees_apart() -> None:
    poses = start_poses((0.0, 0.0), 3)
    assert len(poses) == 3
    assert poses[0].is_close(Pose2D(0.0, -1.5, 0.0), 1e-9)
    assert robot_names(4) == ["lyon", "nevers", "auckland", "robot4"]


def test_centre_clicks_are_seeded_and_a_few_centimetres_off() -> None:
    a = clicked_centers((1.0, 2.0), 200, 0.03, seed=5)
    assert np.array_equal(a, clicked_centers((1.0, 2.0), 200, 0.03, seed=5))
    assert not np.array_equal(a, clicked_centers((1.0, 2.0), 200, 0.03, seed=6))
    err = a - np.array([1.0, 2.0])
    assert 0.02 < err.std() < 0.04
    assert np.array_equal(clicked_centers((1.0, 2.0), 3, 0.0), np.tile([1.0, 2.0], (3, 1)))


LIBRARY = sorted({c.scene for c in library()})
BODY_AND_MARGIN_M = 0.177 + 0.15


@pytest.mark.parametrize("name", LIBRARY)
def test_library_scene_keeps_its_circle_clear_and_its_robots_inside(name: str) -> None:
    scene = load_scene(name)
    assert scene.suite is not None
    assert 1.0 <= scene.circle_radius_m <= 2.5
    geo = compile_scene(scene)
    (cx, cy), r = scene.center, scene.circle_radius_m
    for phi in np.linspace(0.0, 2 * math.pi, 720, endpoint=False):
        x, y = cx + r * math.cos(phi), cy + r * math.sin(phi)
        gap = disc_clearance(x, y, 0.0, geo.solid_segments, geo.solid_circles, geo.solid_arcs)[0]
        assert gap >= BODY_AND_MARGIN_M, (name, math.degrees(phi))
    grid = rasterize(scene, 0.05)
    most = max(c.robots for c in scene.suite.cases)
    for pose in start_poses(scene.center, most, r, scene.first_angle_deg):
        col, row = grid.cell(np.array([pose.x, pose.y]))
        assert grid.data[row, col] == FREE
    # Walls all round: a ray from the centre hits something in every direction.
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    ones = np.ones_like(angles)
    d = cast_rays(
        cx * ones, cy * ones, angles, geo.visible_segments, geo.visible_circles, geo.visible_arcs
    )
    assert np.all(np.isfinite(d))


def test_library_halves_and_what_they_cover() -> None:
    cases = library()
    tune, holdout = select("tune", cases), select("holdout", cases)
    assert {c.case_id for c in tune}.isdisjoint(c.case_id for c in holdout)
    assert len(tune) + len(holdout) == len(cases)
    assert {c.scene for c in tune}.isdisjoint(c.scene for c in holdout)
    assert set(select("smoke", cases)) <= set(tune)
    for half in (tune, holdout):
        scenes = [load_scene(n) for n in sorted({c.scene for c in half})]
        assert {c.robots for c in half} >= {2, 3, 4, 5, 6}
        assert any(isinstance(p, Arc) for s in scenes for p in s.primitives)  # round walls
        assert any(  # a room that is not a rectangle
            isinstance(p, Polyline) and p.label == "wall" and len(p.points) > 4
            for s in scenes
            for p in s.primitives
        )
        assert any(s.center != (0.0, 0.0) for s in scenes)
        radii = [s.circle_radius_m for s in scenes]
        assert min(radii) <= 1.1
        assert max(radii) >= 2.0
        assert len({c.seed for c in half}) == len(half)


def rotated_copy_matches(name: str, degrees: float) -> bool:
    """Whether the scene's visible geometry maps onto itself turned about its centre."""
    scene = load_scene(name)
    geo = compile_scene(scene)
    c = np.array(scene.center)
    turn = Pose2D(0.0, 0.0, math.radians(degrees))
    segs = geo.visible_segments[:, :4].reshape(-1, 2, 2) - c
    circles = geo.visible_circles[:, :3].copy()
    circles[:, :2] -= c

    def same_segment(ab: np.ndarray) -> bool:
        return bool(
            np.any(np.all(np.abs(segs - ab) < 1e-3, axis=(1, 2)))
            or np.any(np.all(np.abs(segs - ab[::-1]) < 1e-3, axis=(1, 2)))
        )

    def same_circle(row: np.ndarray) -> bool:
        return bool(np.any(np.all(np.abs(circles - row) < 1e-3, axis=1)))

    return all(same_segment(turn.apply(ab)) for ab in segs) and all(
        same_circle(np.array([*turn.apply(row[:2]), row[2]])) for row in circles
    )


def test_symmetric_library_rooms_have_their_symmetry() -> None:
    assert rotated_copy_matches("square_90_bare", 90.0)
    assert rotated_copy_matches("hexagon_120", 120.0)
    assert not rotated_copy_matches("hexagon_120", 60.0)
    assert rotated_copy_matches("rect_180_pairs", 180.0)
    assert not rotated_copy_matches("rect_180_pairs", 90.0)
    assert not rotated_copy_matches("square_90_chair", 90.0)  # the chair breaks it


def test_suite_selectors_name_cases_and_parts() -> None:
    cases = library()
    assert [c.case_id for c in select("corridor", cases)] == ["corridor-2r-s4", "corridor-4r-s5"]
    assert select("corridor-4r-s5,smoke", cases) == [
        c for c in cases if c.case_id in {"corridor-4r-s5", "corridor-2r-s4", "l_room-3r-s2"}
    ]
    parts = [select(f"holdout:{k}/3", cases) for k in (1, 2, 3)]
    assert [c for part in parts for c in part] == select("holdout", cases)
    with pytest.raises(ValueError, match="names no case"):
        select("nowhere", cases)
    with pytest.raises(ValueError, match="K/N"):
        select("tune:4/3", cases)


def test_a_case_declared_twice_and_a_bad_suite_are_errors(tmp_path: Path) -> None:
    wall = "objects: [{type: arc, label: wall, center: [0, 0], radius: 3}]\n"
    twice = "suite: {split: tune, cases: [{robots: 2, seed: 1}, {robots: 2, seed: 1}]}\n"
    (tmp_path / "a.yaml").write_text("name: a\n" + wall + twice)
    with pytest.raises(SceneError, match="declared twice"):
        library(tmp_path)
    (tmp_path / "a.yaml").write_text("name: a\n" + wall + "suite: {split: tune, cases: []}\n")
    with pytest.raises(SceneError, match="cases"):
        library(tmp_path)
    (tmp_path / "b.yaml").write_text(
        "name: b\n" + wall + "suite: {split: half, cases: [{robots: 9, seed: 1}]}\n"
    )
    with pytest.raises(SceneError, match="split"):
        load_scene("b", tmp_path)
    (tmp_path / "b.yaml").write_text(
        "name: b\nobjects: [{type: arc, label: wall, center: [0, 0], radius: 3, "
        "start_deg: 10, end_deg: 10}]\n"
    )
    with pytest.raises(SceneError, match="end_deg"):
        load_scene("b", tmp_path)


def test_a_scene_survives_its_json_round_trip() -> None:
    for name in ("stadium", "two_chairs_and_box", "l_room"):
        scene = load_scene(name)
        again = scene_from_json(json.loads(json.dumps(scene.to_json())))
        assert again == scene
