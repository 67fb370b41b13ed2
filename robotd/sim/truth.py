"""The ground truth of a simulated run, read back from its files: the truth log
(:class:`Truth`, what :class:`robotd.sim.world.World` wrote to ``truth.jsonl``), the true
merge angles and how far a robot's SLAM poses and merge rotations are from them, and the
scene's ground-truth occupancy raster and its PNG with the robots' trajectories. Apart
from the world, so that scoring a finished run folder needs neither its kernels nor a
live :class:`~robotd.sim.world.World`.

The raster is what a perfect lidar map would hold, in the ROS int8 convention of
:class:`robotd.messages.OccupancyGrid`: 100 where a visible primitive's outline crosses the
cell, 0 in the free space the robots can reach (cells 4-connected to their start positions
without crossing an outline), -1 everywhere else: inside closed shapes, beyond the walls of
a room that does not fill its bounding box (an L, a round hall), outside the bounds.
Row r, column c covers ``origin + (c, r) · resolution``, rows going up in y.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from robotd.arrays import FloatArray, Int8Array
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import OccupancyGrid, PoseStamped
from robotd.sim.scene import Scene, compile_scene, start_poses

OCCUPIED, FREE, UNKNOWN = 100, 0, -1
ROBOT_COLOURS = ((0, 170, 0), (210, 0, 0), (0, 0, 220))
"""Green, red, blue: the report's colour per robot (§3.3.3, Fig. 3.16)."""


@dataclass(frozen=True, eq=False)
class TruthGrid:
    data: Int8Array
    origin: tuple[float, float]
    """World coordinates of the lower-left corner of cell (0, 0)."""
    resolution: float

    def cell(self, xy: FloatArray) -> npt.NDArray[np.int64]:
        """(col, row) indices of world points (N, 2)."""
        scaled = (np.asarray(xy, dtype=np.float64) - np.asarray(self.origin)) / self.resolution
        idx: npt.NDArray[np.int64] = np.floor(scaled).astype(np.int64)
        return idx

    def to_message(self, stamp: float = 0.0) -> OccupancyGrid:
        """The raster as an :class:`OccupancyGrid` in world coordinates."""
        return OccupancyGrid(stamp, self.resolution, Pose2D(*self.origin, 0.0), self.data.copy())


def _points_in_polygon(points: FloatArray, poly: FloatArray) -> npt.NDArray[np.bool_]:
    """Even-odd rule for many points against one polygon."""
    x, y = points[:, 0:1], points[:, 1:2]
    x1, y1 = poly[None, :, 0], poly[None, :, 1]
    x2, y2 = np.roll(poly, -1, axis=0)[None, :, 0], np.roll(poly, -1, axis=0)[None, :, 1]
    crosses = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    inside: npt.NDArray[np.bool_] = (crosses & (x < xi)).sum(axis=1) % 2 == 1
    return inside


def reachable(
    passable: npt.NDArray[np.bool_], seeds: npt.NDArray[np.int64]
) -> npt.NDArray[np.bool_]:
    """Cells 4-connected to the seed cells (rows, cols) through passable cells.

    4-connectivity, because a rasterised outline is only 8-connected: a 4-connected fill
    never leaks through it diagonally.
    """
    region = np.zeros_like(passable)
    for r, c in seeds:
        if 0 <= r < passable.shape[0] and 0 <= c < passable.shape[1] and passable[r, c]:
            region[r, c] = True
    while True:
        grown = region.copy()
        grown[1:, :] |= region[:-1, :]
        grown[:-1, :] |= region[1:, :]
        grown[:, 1:] |= region[:, :-1]
        grown[:, :-1] |= region[:, 1:]
        grown &= passable
        if np.array_equal(grown, region):
            return region
        region = grown


def rasterize(scene: Scene, resolution: float = 0.05, margin_m: float = 0.25) -> TruthGrid:
    """Ground-truth occupancy grid of a scene (module docstring)."""
    geo = compile_scene(scene)
    xmin, ymin, xmax, ymax = geo.bounds
    origin = (xmin - margin_m, ymin - margin_m)
    width = math.ceil((xmax - xmin + 2 * margin_m) / resolution)
    height = math.ceil((ymax - ymin + 2 * margin_m) / resolution)
    grid = TruthGrid(np.full((height, width), UNKNOWN, dtype=np.int8), origin, resolution)
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    centres = np.stack([cols.ravel(), rows.ravel()], axis=1) * resolution + np.asarray(origin)
    centres += resolution / 2
    inside = (
        (centres[:, 0] >= xmin)
        & (centres[:, 0] <= xmax)
        & (centres[:, 1] >= ymin)
        & (centres[:, 1] <= ymax)
    )
    hidden = np.zeros(len(centres), dtype=bool)
    for poly in geo.polygons:
        hidden |= _points_in_polygon(centres, poly)
    for cx, cy, r in geo.discs:
        hidden |= np.hypot(centres[:, 0] - cx, centres[:, 1] - cy) < r
    open_cells = (inside & ~hidden).reshape(height, width)
    step = resolution / 4
    samples: list[FloatArray] = []
    for x1, y1, x2, y2, _ in geo.visible_segments:
        n = max(2, math.ceil(math.hypot(x2 - x1, y2 - y1) / step) + 1)
        u = np.linspace(0.0, 1.0, n)[:, None]
        samples.append(np.array([x1, y1]) + u * np.array([x2 - x1, y2 - y1]))
    for cx, cy, r, _ in geo.visible_circles:
        n = max(16, math.ceil(2 * math.pi * r / step))
        a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        samples.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1))
    for cx, cy, r, start, span, _ in geo.visible_arcs:
        n = max(16, math.ceil(span * r / step) + 1)
        a = np.linspace(start, start + span, n)
        samples.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1))
    outline = np.zeros((height, width), dtype=bool)
    if samples:
        idx = grid.cell(np.vstack(samples))
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < width) & (idx[:, 1] >= 0) & (idx[:, 1] < height)
        outline[idx[ok, 1], idx[ok, 0]] = True
    starts = start_poses(scene.center, 8, scene.circle_radius_m, scene.first_angle_deg)
    seeds = grid.cell(np.array([[p.x, p.y] for p in starts]))[:, ::-1]
    grid.data[reachable(open_cells & ~outline, seeds)] = FREE
    grid.data[outline] = OCCUPIED
    return grid


def render_truth_png(
    path: Path,
    grid: TruthGrid,
    trajectories: Mapping[str, FloatArray] | None = None,
    *,
    center: tuple[float, float] | None = None,
    circle_radius_m: float | None = None,
    starts: Sequence[Pose2D] = (),
    scale: int = 4,
) -> None:
    """Write the truth map (occupied black, free white, unknown grey) with trajectories.

    ``trajectories`` maps robot names to (T, 2+) world positions, drawn in the report's
    robot colours; start poses are dots, the centre a cross, the nominal circle thin grey.
    """
    from PIL import Image, ImageDraw

    grey = np.full(grid.data.shape, 205, dtype=np.uint8)
    grey[grid.data == FREE] = 255
    grey[grid.data == OCCUPIED] = 0
    rgb = np.repeat(np.flipud(grey)[:, :, None], 3, axis=2)
    img = Image.fromarray(rgb).resize(
        (rgb.shape[1] * scale, rgb.shape[0] * scale), Image.Resampling.NEAREST
    )
    draw = ImageDraw.Draw(img)
    height = img.size[1]

    def px(x: float, y: float) -> tuple[float, float]:
        return (
            (x - grid.origin[0]) / grid.resolution * scale,
            height - (y - grid.origin[1]) / grid.resolution * scale,
        )

    if center is not None and circle_radius_m is not None:
        (x0, y0), (x1, y1) = (
            px(center[0] - circle_radius_m, center[1] + circle_radius_m),
            px(center[0] + circle_radius_m, center[1] - circle_radius_m),
        )
        draw.ellipse((x0, y0, x1, y1), outline=(150, 150, 150))
    for k, (_, xy) in enumerate((trajectories or {}).items()):
        pts = [px(float(p[0]), float(p[1])) for p in xy]
        if len(pts) > 1:
            draw.line(pts, fill=ROBOT_COLOURS[k % len(ROBOT_COLOURS)], width=2)
    for k, pose in enumerate(starts):
        x, y = px(pose.x, pose.y)
        draw.ellipse((x - 5, y - 5, x + 5, y + 5), fill=ROBOT_COLOURS[k % len(ROBOT_COLOURS)])
    if center is not None:
        x, y = px(*center)
        draw.line((x - 6, y, x + 6, y), fill=(255, 140, 0), width=2)
        draw.line((x, y - 6, x, y + 6), fill=(255, 140, 0), width=2)
    img.save(path)


def true_merge_angle(ours_start: Pose2D, peer_start: Pose2D) -> float:
    """The rotation about the centre that maps the peer's centre frame into ours (eq. 3.9).

    Each robot's centre frame has its map's orientation (§3.2), and its map is its start
    pose, so ``p_ours = R(θ_peer - θ_ours) p_peer`` (the sign of ``MergeResult.rotations``).
    """
    return wrap_angle(peer_start.theta - ours_start.theta)


@dataclass(frozen=True, eq=False)
class Truth:
    """A truth log read back: header, pose times (T,), poses (T, n, 3), collisions."""

    header: dict[str, object]
    times: FloatArray
    poses: FloatArray
    collisions: list[dict[str, object]]

    def pose_at(self, i: int, times: npt.ArrayLike) -> FloatArray:
        """Robot ``i``'s true world poses (N, 3) at ``times``, interpolated linearly."""
        t = np.asarray(times, dtype=np.float64)
        th = np.unwrap(self.poses[:, i, 2])
        out = np.stack(
            [
                np.interp(t, self.times, self.poses[:, i, 0]),
                np.interp(t, self.times, self.poses[:, i, 1]),
                np.interp(t, self.times, th),
            ],
            axis=-1,
        )
        out[..., 2] = (out[..., 2] + np.pi) % (2 * np.pi) - np.pi
        return out

    @property
    def names(self) -> list[str]:
        """The robots' names, in the world's index order."""
        robots = self.header.get("robots")
        return [str(r["name"]) for r in robots] if isinstance(robots, list) else []

    def start(self, i: int) -> Pose2D:
        robots = self.header["robots"]
        assert isinstance(robots, list)
        return Pose2D(*robots[i]["start"])

    def merge_angle(self, ours: int, peer: int) -> float:
        """The true merge rotation of ``peer``'s map into ``ours`` (:func:`true_merge_angle`)."""
        return true_merge_angle(self.start(ours), self.start(peer))

    def in_map_frame(self, i: int, poses: FloatArray) -> FloatArray:
        """World poses (N, 3) of robot ``i`` expressed in its SLAM map frame (its start pose).

        SLAM's trajectory error is the difference between its poses and these.
        """
        start = self.start(i)
        inv = start.inverse()
        xy = inv.apply(poses[:, :2])
        th = (poses[:, 2] - start.theta + np.pi) % (2 * np.pi) - np.pi
        return np.column_stack([xy, th])


def read_truth(path: Path) -> Truth:
    """Read a truth JSON-lines file written by :class:`World` (a killed run's too: its last
    line may be cut short)."""
    header: dict[str, object] = {}
    times: list[float] = []
    poses: list[list[list[float]]] = []
    collisions: list[dict[str, object]] = []
    with path.open() as f:
        lines = f.read().split("\n")
    for k, line in enumerate(lines):
        if not line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            if k == len(lines) - 1:
                break  # the line a killed run was writing
            raise
        kind = rec.get("type")
        if kind == "header":
            header = rec
        elif kind == "poses":
            times.append(rec["t"])
            poses.append(rec["poses"])
        elif kind == "collision":
            collisions.append(rec)
    robots = header.get("robots")
    n = len(robots) if isinstance(robots, list) else 0
    return Truth(header, np.array(times), np.array(poses).reshape(-1, n, 3), collisions)


MERGE_TOL_DEG = 2.0
"""A merge is correct when every rotation is within this of the true one (the merge cases'
criterion)."""


def slam_errors(truth: Truth, i: int, poses: Sequence[PoseStamped]) -> dict[str, Any]:
    """Trajectory error of robot i's SLAM poses against the truth, in its map frame."""
    if not poses:
        return {"poses": 0}
    t = np.array([p.stamp for p in poses])
    inside = (t >= truth.times[0]) & (t <= truth.times[-1])
    t = t[inside]
    est = np.array([[p.pose.x, p.pose.y, p.pose.theta] for p in poses])[inside]
    if len(t) == 0:
        return {"poses": 0}
    ref = truth.in_map_frame(i, truth.pose_at(i, t))
    dxy = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    dth = np.degrees(np.abs((est[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return {
        "poses": len(t),
        "trans_mean_m": float(dxy.mean()),
        "trans_rms_m": float(np.sqrt((dxy**2).mean())),
        "trans_max_m": float(dxy.max()),
        "trans_final_m": float(dxy[-1]),
        "rot_mean_deg": float(dth.mean()),
        "rot_max_deg": float(dth.max()),
        "rot_final_deg": float(dth[-1]),
    }


def merge_errors_deg(
    truth: Truth, i: int, names: Sequence[str], rotations: dict[str, float]
) -> dict[str, float]:
    """How far (degrees) each of robot i's rotations of a named peer is from the true one."""
    out = {}
    for peer, angle in rotations.items():
        if peer in names:
            true = truth.merge_angle(i, names.index(peer))
            out[peer] = abs(math.degrees(wrap_angle(angle - true)))
    return out
