"""Ground-truth raster and PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from robotd.sim.scene import load_scene
from robotd.sim.truth import FREE, OCCUPIED, UNKNOWN, rasterize, render_truth_png
from robotd.sim.world import World


def value_at(grid, x: float, y: float) -> int:  # type: ignore[no-untyped-def]
    c, r = grid.cell(np.array([x, y]))
    return int(grid.data[r, c])


def test_raster_of_the_room() -> None:
    grid = rasterize(load_scene("one_chair"), 0.05)
    assert grid.data.dtype == np.int8
    assert grid.data.shape == (130, 150)  # 6 + 2·0.25 m by 7 + 2·0.25 m
    assert grid.origin == (-3.75, -3.25)
    assert value_at(grid, 0.0, 0.0) == FREE
    assert value_at(grid, 3.5, 1.0) == OCCUPIED
    assert value_at(grid, 0.0, -3.0) == OCCUPIED
    assert value_at(grid, 3.7, 0.0) == UNKNOWN
    assert value_at(grid, 2.4, 1.0) == UNKNOWN  # inside a pillar
    assert value_at(grid, 2.4 + 0.175 - 0.01, 1.0) == OCCUPIED
    # Chair: the legs and the post are marked, between them is free space.
    (c0, r0), (c1, r1) = grid.cell(np.array([[0.35, -0.05], [1.15, 0.75]]))
    occupied_near_chair = int((grid.data[r0:r1, c0:c1] == OCCUPIED).sum())
    assert 5 <= occupied_near_chair <= 5 * 4
    assert value_at(grid, 0.75 + 0.1, 0.35 + 0.1) == FREE
    msg = grid.to_message(stamp=1.0)
    assert (msg.width, msg.height, msg.resolution) == (150, 130, 0.05)
    assert (msg.origin.x, msg.origin.y) == grid.origin


def test_truth_png_with_trajectories(tmp_path: Path) -> None:
    scene = load_scene("chair_and_box")
    world = World(scene, seed=1)
    for i in range(3):
        world.command(i, 0.0, 190.0, 210.0)
    world.step_to(5.0)
    _, poses = world.trajectory()
    grid = rasterize(scene, 0.05)
    path = tmp_path / "truth.png"
    trajectories = {name: poses[:, i, :2] for i, name in enumerate(world.names)}
    render_truth_png(
        path,
        grid,
        trajectories,
        center=scene.center,
        circle_radius_m=1.5,
        starts=world.start_poses,
        scale=3,
    )
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (130 * 3, 150 * 3, 3)
    green = (img[:, :, 1] > 150) & (img[:, :, 0] < 50) & (img[:, :, 2] < 50)
    assert green.sum() > 50


def test_raster_of_an_l_shaped_and_a_round_room() -> None:
    from robotd.sim.scene import Arc, Polyline, Scene

    points = [(-3.0, -3.0), (3.0, -3.0), (3.0, 0.0), (0.0, 0.0), (0.0, 3.0), (-3.0, 3.0)]
    wall = Polyline(type="polyline", label="wall", closed=True, points=points)
    grid = rasterize(Scene("l", "", None, (-1.5, -1.5), 1.0, -90.0, (wall,)), 0.05)
    assert value_at(grid, -1.5, 1.5) == FREE
    assert value_at(grid, 1.5, -1.5) == FREE
    assert value_at(grid, 1.5, 1.5) == UNKNOWN  # the missing quarter, beyond the walls
    assert value_at(grid, 1.5, 0.0) == OCCUPIED
    ring = Arc(type="arc", label="wall", center=(1.0, 0.0), radius=2.0)
    grid = rasterize(Scene("round", "", None, (1.0, 0.0), 1.0, -90.0, (ring,)), 0.05)
    assert grid.origin == (-1.25, -2.25)
    assert value_at(grid, 1.0, 0.0) == FREE
    assert value_at(grid, -0.7, 1.7) == UNKNOWN  # a corner of the bounding box
    assert value_at(grid, 3.0 - 0.01, 0.0) == OCCUPIED
    assert value_at(grid, 1.0 + 2.0 * np.cos(2.0) * 0.999, 2.0 * np.sin(2.0) * 0.999) == OCCUPIED
