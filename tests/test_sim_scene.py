"""Scene files: they load, they hold Table 3.1's eight set-ups, start poses and centre clicks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robotd.frames import Pose2D
from robotd.sim.scene import (
    SceneError,
    clicked_centers,
    compile_scene,
    load_scene,
    robot_names,
    scene_names,
    start_poses,
)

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
    assert scene_names() == EXPECTED + EXTRA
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
