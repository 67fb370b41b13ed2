"""What is physically possible: the bounds of every number that enters a robot.

Numbers reach a robot from four places: the operator's control socket, its peers' frames,
its config file and the environment (which overrides the file). Each of them is checked
here against one set of bounds, the config's ``limits`` section
(:class:`LimitsConfig`), so that no entry point is looser than another:

* a position (a centre, a pose, a map's corner) is finite and within ``max_coord_m`` of its
  frame's origin on each axis;
* a scene centre lies within the robot's own map grown by ``center_margin_m``: a robot circles
  what its lidar has seen (the report's operator clicks the centre on the robot's map, §3.2.4).
  The operator's centre is checked against our map, a peer's against that peer's map;
* a goal's circle (radius d about the centre, eqs. 3.1-3.8) has d in (robot radius,
  ``max_goal_d_m``] and reaches no farther than the map and its margin; its speed is one
  the base can drive;
* a map's resolution is within [``min_resolution_m``, ``max_resolution_m``], its cells at most
  ``max_map_cells`` and its corners within ``max_coord_m``;
* the merge sees each map only within ``merge_reach_m`` of its centre
  (its window), so the rasters it allocates, and with them its memory and time, are
  bounded by the config whatever a peer sends (:func:`merge_raster_cells`;
  ``robotd.merge.worker.merge_window``). They were sized
  by a map's extent from its centre: a centre 10 km away made every robot's merge allocate
  149 GiB.

A check raises :class:`OutOfBounds` with a short ``reason`` (what a counter is named) and a
message for people; the entry point turns it into its own error (an error reply on the
control socket, a rejected frame on the wire, a ``FILE: path: message`` config line, a
counted rejection at the merge's intake).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import Field

from robotd.section import Section

if TYPE_CHECKING:
    from robotd.config import RobotConfig
    from robotd.frames import Pose2D
    from robotd.messages import OccupancyGrid
    from robotd.slam.config import SlamConfig


class LimitsConfig(Section):
    """What is physically possible (robotd/limits.py): every number that enters the robot,
    from the control socket, a peer, this file or the environment, is checked against these."""

    max_coord_m: float = Field(100.0, gt=0.0)
    """No position (a centre, a pose, a map's corner) lies farther than this from its frame's
    origin on either axis: a robot circling a scene stays near where its map started."""
    center_margin_m: float = Field(2.0, ge=0.0)
    """A scene centre may lie this far outside the map of the robot that set it; a goal's
    circle and a peer's pose reach this far beyond it."""
    min_resolution_m: float = Field(0.02, gt=0.0)
    """Finest map resolution accepted (ours and the peers')."""
    max_resolution_m: float = Field(0.5, gt=0.0)
    """Coarsest map resolution accepted."""
    max_map_cells: int = Field(2000 * 2000, gt=0)
    """Largest grid (width × height) accepted; a peer's is checked before decompressing."""
    merge_reach_m: float = Field(20.0, gt=0.0)
    """The merge sees each map within this of its centre (a square of this half side), so
    that its rasters, memory and time are bounded whatever a peer sends (at most
    ``limits.merge_raster_cells`` cells per map)."""
    max_goal_d_m: float = Field(25.0, gt=0.0)
    """Largest circle radius a goal may ask for (it must also reach into the map)."""


class OutOfBounds(ValueError):
    """A number outside what is physically possible; ``reason`` names its counter."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned rectangle of a map frame, metres."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def grown(self, margin: float) -> Box:
        return Box(self.xmin - margin, self.ymin - margin, self.xmax + margin, self.ymax + margin)

    def contains(self, x: float, y: float) -> bool:
        return self.xmin <= x <= self.xmax and self.ymin <= y <= self.ymax

    def reach(self, x: float, y: float) -> float:
        """Distance from (x, y) to the box's farthest corner."""
        return math.hypot(max(x - self.xmin, self.xmax - x), max(y - self.ymin, self.ymax - y))

    def __str__(self) -> str:
        return f"x {self.xmin:.2f}..{self.xmax:.2f} m, y {self.ymin:.2f}..{self.ymax:.2f} m"


def grid_box(resolution: float, origin: Pose2D, width: int, height: int) -> Box:
    """The map-frame bounding box of a grid's four corners (its axes turned by origin.theta)."""
    c, s = math.cos(origin.theta), math.sin(origin.theta)
    w, h = width * resolution, height * resolution
    xs = [origin.x + c * u - s * v for u, v in ((0.0, 0.0), (w, 0.0), (0.0, h), (w, h))]
    ys = [origin.y + s * u + c * v for u, v in ((0.0, 0.0), (w, 0.0), (0.0, h), (w, h))]
    return Box(min(xs), min(ys), max(xs), max(ys))


def map_box(grid: OccupancyGrid) -> Box:
    return grid_box(grid.resolution, grid.origin, grid.width, grid.height)


def slam_box(slam: SlamConfig) -> Box:
    """The area SLAM's map starts with: the robot's own map before its first update."""
    return Box(slam.xmin, slam.ymin, slam.xmax, slam.ymax)


def own_box(robot: RobotConfig, grid: OccupancyGrid | None) -> Box:
    """The robot's own map: the latest one SLAM published, else the area it starts with."""
    return slam_box(robot.slam) if grid is None else map_box(grid)


def check_operator_center(
    robot: RobotConfig, x: float, y: float, grid: OccupancyGrid | None
) -> None:
    """An operator's centre (control socket, station) on this robot's own map ``grid``
    (the latest SLAM published, or None) and its margin."""
    check_center(robot.limits, "the centre", x, y, own_box(robot, grid))


def check_operator_goal(
    robot: RobotConfig,
    d: float,
    theta: float,
    speed: float | None,
    direction: int,
    center: tuple[float, float] | None,
    grid: OccupancyGrid | None,
) -> None:
    """An operator's goal for this robot: its radius, its base's speed, and a circle about
    ``center`` that stays within the robot's own map and its margin (with no centre yet,
    only ``max_goal_d_m`` bounds it)."""
    reach = (
        None
        if center is None
        else own_box(robot, grid).grown(robot.limits.center_margin_m).reach(*center)
    )
    check_goal(
        robot.limits, d, theta, speed, direction,
        min_d=robot.nav.guards.robot_radius, max_speed=robot.devices.base.max_v, reach=reach,
    )  # fmt: skip


# --- checks --------------------------------------------------------------------------------


def check_finite(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise OutOfBounds("not_finite", f"{what} must be finite")


def check_position(limits: LimitsConfig, what: str, x: float, y: float) -> None:
    """Finite and within ``max_coord_m`` of its frame's origin on each axis."""
    check_finite(what, x, y)
    bound = limits.max_coord_m
    if abs(x) > bound or abs(y) > bound:
        raise OutOfBounds(
            "beyond_coord", f"{what} ({x:.6g}, {y:.6g}) is more than {bound:g} m from the origin"
        )


def check_pose(limits: LimitsConfig, what: str, pose: Pose2D) -> None:
    check_finite(f"{what} heading", pose.theta)
    check_position(limits, what, pose.x, pose.y)


def check_center(limits: LimitsConfig, what: str, x: float, y: float, own: Box) -> None:
    """A scene centre inside ``own`` (that robot's map) grown by the margin."""
    check_position(limits, what, x, y)
    if not own.grown(limits.center_margin_m).contains(x, y):
        raise OutOfBounds(
            "center_outside_map",
            f"{what} ({x:.3f}, {y:.3f}) is more than {limits.center_margin_m:g} m outside "
            f"the map ({own})",
        )


def check_near_map(
    limits: LimitsConfig, what: str, pose: Pose2D, center: tuple[float, float], grid: Box
) -> None:
    """A pose in a centre frame whose map-frame position is inside the map and its margin."""
    check_pose(limits, what, pose)
    x, y = center[0] + pose.x, center[1] + pose.y
    if not grid.grown(limits.center_margin_m).contains(x, y):
        raise OutOfBounds(
            "pose_outside_map",
            f"{what} at ({x:.3f}, {y:.3f}) in its map frame is more than "
            f"{limits.center_margin_m:g} m outside its map ({grid})",
        )


def check_goal(
    limits: LimitsConfig,
    d: float,
    theta: float,
    speed: float | None,
    direction: int,
    *,
    min_d: float,
    max_speed: float,
    reach: float | None = None,
) -> None:
    """A goal (d, θ) on the circle of radius d about the centre (eqs. 3.1-3.8).

    ``min_d`` is the robot's radius (it cannot circle a point inside itself), ``max_speed``
    the base's; ``reach``, when the centre is known, is how far the map and its margin
    extend from the centre: a circle beyond it leaves everything the robot has seen.
    """
    check_finite("'d' and 'theta_deg'", d, theta)
    top = limits.max_goal_d_m if reach is None else min(limits.max_goal_d_m, reach)
    if not min_d < d <= top:
        why = "" if top == limits.max_goal_d_m else " (the map and its margin end there)"
        raise OutOfBounds("goal_distance", f"'d' must be in ({min_d:g}, {top:.2f}] m{why}")
    if direction not in (-1, 0, 1):
        raise OutOfBounds("goal_direction", "'direction' must be -1, 0 or 1")
    if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= max_speed):
        raise OutOfBounds("goal_speed", f"'speed' must be in (0, {max_speed:g}] m/s")


def check_map_header(
    limits: LimitsConfig, what: str, resolution: float, origin: Pose2D, width: int, height: int
) -> None:
    """Resolution, size and position of a grid, before a byte of its cells is looked at."""
    check_finite(f"{what} resolution", resolution)
    if not limits.min_resolution_m <= resolution <= limits.max_resolution_m:
        raise OutOfBounds(
            "resolution",
            f"{what} resolution {resolution:g} m outside "
            f"[{limits.min_resolution_m:g}, {limits.max_resolution_m:g}] m",
        )
    if width < 1 or height < 1 or width * height > limits.max_map_cells:
        raise OutOfBounds(
            "map_size", f"{what} of {width}×{height} cells (at most {limits.max_map_cells})"
        )
    check_pose(limits, f"{what} origin", origin)
    box = grid_box(resolution, origin, width, height)
    check_position(limits, f"{what} corner", box.xmin, box.ymin)
    check_position(limits, f"{what} corner", box.xmax, box.ymax)


def check_map(limits: LimitsConfig, what: str, grid: OccupancyGrid) -> None:
    if grid.data.ndim != 2:
        raise OutOfBounds("map_size", f"{what} is not a 2-D grid")
    check_map_header(limits, what, grid.resolution, grid.origin, grid.width, grid.height)


# --- the merge's window ----------------------------------------------------------------------


def merge_raster_cells(limits: LimitsConfig, roi_size: float, translation: float) -> int:
    """An upper bound on the cells of one raster the merge prepares for a map.

    A windowed map reaches at most √2·(reach + a cell) from its centre; the merge's rasters
    cover the farthest of all maps (or the ROI's circumcircle and a margin, if farther),
    moved by the translation search, plus two cells, at each map's own resolution, the
    finest being ``min_resolution_m`` (robotd/merge/merger.py ``Merger.radius``).
    """
    sqrt2, res = math.sqrt(2.0), limits.max_resolution_m
    extent = max(sqrt2 * (limits.merge_reach_m + res), 0.5 * sqrt2 * roi_size + 3.0 * res)
    radius = extent + sqrt2 * translation + 2.0 * res
    side = 2 * (math.ceil(radius / limits.min_resolution_m) + 2)
    return side * side


# --- the config as a whole ---------------------------------------------------------------------


def config_problems(robot: RobotConfig) -> list[tuple[str, str]]:
    """What a config asks for that no robot can do, as (dotted path, message).

    Each section validates its own fields; these are the bounds that span sections (a
    speed the base cannot drive, a centre outside the map SLAM starts with ...).
    """
    lim = robot.limits
    out: list[tuple[str, str]] = []

    def check(path: str, fn: Callable[..., None], *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except OutOfBounds as exc:
            out.append((path, str(exc)))

    if lim.max_resolution_m < lim.min_resolution_m:
        out.append(("limits.max_resolution_m", "must be at least limits.min_resolution_m"))
    if lim.center_margin_m >= lim.merge_reach_m:
        out.append(("limits.center_margin_m", "must be less than limits.merge_reach_m"))
    roi_reach = 0.5 * math.sqrt(2.0) * robot.merge.roi_size
    if roi_reach > lim.merge_reach_m:
        out.append(
            ("merge.roi_size", f"its corners ({roi_reach:.2f} m) beyond limits.merge_reach_m")
        )
    slam = robot.slam
    if not (slam.xmin < slam.xmax and slam.ymin < slam.ymax):
        out.append(("slam", "the initial map needs xmin < xmax and ymin < ymax"))
    else:
        check("slam", check_position, lim, "the initial map's corner", slam.xmin, slam.ymin)
        check("slam", check_position, lim, "the initial map's corner", slam.xmax, slam.ymax)
    if not lim.min_resolution_m <= slam.delta <= lim.max_resolution_m:
        out.append(
            (
                "slam.delta",
                f"{slam.delta:g} m outside limits "
                f"[{lim.min_resolution_m:g}, {lim.max_resolution_m:g}] m",
            )
        )
    nav = robot.nav
    if nav.center is not None:
        check("nav.center", check_center, lim, "the centre", *nav.center, slam_box(slam))
    base = robot.devices.base
    for i, (d, theta_deg) in enumerate(nav.goals):
        check(
            f"nav.goals[{i}]", check_goal, lim, d, math.radians(theta_deg), None, 0,
            min_d=nav.guards.robot_radius, max_speed=base.max_v,
        )  # fmt: skip
    ctrl = nav.controller
    for name in ("speed", "min_speed", "radius_speed"):
        if getattr(ctrl, name) > base.max_v:
            out.append((f"nav.controller.{name}", f"above the base's max_v ({base.max_v:g} m/s)"))
    if ctrl.min_speed > ctrl.speed:
        out.append(("nav.controller.min_speed", "above nav.controller.speed"))
    if ctrl.max_omega > base.max_omega:
        out.append(
            ("nav.controller.max_omega", f"above the base's max_omega ({base.max_omega:g} rad/s)")
        )
    if nav.safety.backoff_speed > base.max_v:
        out.append(("nav.safety.backoff_speed", f"above the base's max_v ({base.max_v:g} m/s)"))
    return out
