"""Scenes of the simulated world: the report's room (Fig. 3.12), Table 3.1's eight set-ups and
the scene library (other room shapes, symmetries, clutter, radii and fleet sizes).

A scene file in ``configs/worlds/*.yaml`` lists primitives in world coordinates (metres,
counter-clockwise degrees). A file may ``extends:`` another one (the room) and add objects,
and may declare its cases in the scene library (``suite``: which half, robots, seeds).
Each primitive says whether the lidar sees it (``visible``) and whether the robot's disc
bumps into it (``solid``): a chair is four thin visible legs and a centre post (the report
sees "three legs and a center point", §3.3.3) over an invisible but solid seat footprint.

:func:`compile_scene` turns the primitives into the flat arrays the numba kernels take:
segments ``(M, 5)`` = x1, y1, x2, y2, label id; circles ``(K, 4)`` = cx, cy, r, label id;
arcs ``(A, 6)`` = cx, cy, r, start, span (radians), label id (:mod:`robotd.sim.raycast`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    TypeAdapter,
    ValidationError,
    model_validator,
)

from robotd.arrays import FloatArray
from robotd.frames import Pose2D

Point = tuple[float, float]

WORLDS_DIR = Path(__file__).resolve().parents[2] / "configs" / "worlds"
"""The scene files shipped with the repository."""

ROBOT_NAMES = ("lyon", "nevers", "auckland")
"""The report's three robots (§3.2.3, Fig. 3.8); further robots are named robot4, robot5..."""


class _Primitive(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str
    """What a collision reports as hit (``wall``, ``pillar_1``, ``chair_1``...)."""
    visible: bool = True
    """Seen by the lidar."""
    solid: bool = True
    """Stops the robot's disc."""


class Segment(_Primitive):
    type: Literal["segment"]
    a: Point
    b: Point


class Polyline(_Primitive):
    type: Literal["polyline"]
    points: list[Point] = Field(min_length=2)
    closed: bool = False
    filled: bool = False
    """A closed outline around a solid object (hidden inside), not around free space."""


class Box(_Primitive):
    """A rotated rectangle, seen by its outline."""

    type: Literal["box"]
    center: Point
    size: tuple[PositiveFloat, PositiveFloat]
    angle_deg: float = 0.0


class Circle(_Primitive):
    type: Literal["circle"]
    center: Point
    radius: PositiveFloat


class Chair(_Primitive):
    """Four legs at the corners of a square, a centre post, and a solid, invisible seat."""

    type: Literal["chair"]
    center: Point
    angle_deg: float = 0.0
    leg_spacing: PositiveFloat = 0.42
    leg_radius: PositiveFloat = 0.015
    post_radius: float = Field(0.02, ge=0.0)
    """0 for a chair without a visible centre."""


class Arc(_Primitive):
    """A thin curved wall: the circle's counter-clockwise part from ``start_deg`` to
    ``end_deg`` (a whole round wall by default), seen and hit from either side."""

    type: Literal["arc"]
    center: Point
    radius: PositiveFloat
    start_deg: float = 0.0
    end_deg: float = 360.0

    @model_validator(mode="after")
    def _span(self) -> Arc:
        if not 0.0 < self.end_deg - self.start_deg <= 360.0:
            raise ValueError("an arc needs 0 < end_deg - start_deg <= 360")
        return self


AnyPrimitive = Segment | Polyline | Box | Circle | Chair | Arc
Primitive = Annotated[AnyPrimitive, Field(discriminator="type")]


class SuiteCase(BaseModel):
    """One run of a scene in the library: how many robots, which seed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robots: int = Field(ge=2, le=6)
    seed: int = Field(ge=0)
    subsets: tuple[str, ...] = ()
    """Further named subsets this case belongs to (``smoke``: the default quick run)."""


class SuiteEntry(BaseModel):
    """A scene's place in the library: its half and its cases."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    split: Literal["tune", "holdout"]
    """Merging, SLAM and navigation are tuned on ``tune``; ``holdout`` is only reported."""
    cases: tuple[SuiteCase, ...] = Field(min_length=1)


class SceneFile(BaseModel):
    """One ``configs/worlds/*.yaml`` file as written."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str = ""
    extends: str | None = None
    """Scene whose primitives and defaults this one starts from."""
    table_scene: int | None = Field(None, ge=1, le=8)
    """Row of the report's Table 3.1 this scene reproduces."""
    center: Point | None = None
    """The scene centre (the operator's click target) in world coordinates."""
    circle_radius_m: PositiveFloat | None = None
    first_angle_deg: float | None = None
    """Polar angle about the centre of the first robot's start position."""
    objects: list[Primitive] = Field(default_factory=list)
    suite: SuiteEntry | None = None
    """This file's cases in the scene library (not inherited through ``extends``)."""


@dataclass(frozen=True)
class Scene:
    """A scene with its ``extends`` chain resolved."""

    name: str
    description: str
    table_scene: int | None
    center: Point
    circle_radius_m: float
    first_angle_deg: float
    primitives: tuple[AnyPrimitive, ...]
    suite: SuiteEntry | None = None

    def to_json(self) -> dict[str, Any]:
        """The resolved scene as plain JSON (a run folder keeps it: :func:`scene_from_json`)."""
        return {
            "name": self.name,
            "description": self.description,
            "table_scene": self.table_scene,
            "center": list(self.center),
            "circle_radius_m": self.circle_radius_m,
            "first_angle_deg": self.first_angle_deg,
            "objects": [p.model_dump(mode="json") for p in self.primitives],
            "suite": None if self.suite is None else self.suite.model_dump(mode="json"),
        }


_PRIMITIVES: TypeAdapter[list[AnyPrimitive]] = TypeAdapter(list[Primitive])


def scene_from_json(data: dict[str, Any]) -> Scene:
    """The scene :meth:`Scene.to_json` wrote, exactly."""
    try:
        prims = _PRIMITIVES.validate_python(data["objects"])
        suite = None if data.get("suite") is None else SuiteEntry.model_validate(data["suite"])
        cx, cy = data["center"]
        return Scene(
            str(data["name"]),
            str(data["description"]),
            data["table_scene"],
            (float(cx), float(cy)),
            float(data["circle_radius_m"]),
            float(data["first_angle_deg"]),
            tuple(prims),
            suite,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise SceneError(f"not a scene: {exc}") from exc


class SceneError(ValueError):
    """A scene file that is missing, malformed or extends itself."""


def scene_names(worlds_dir: Path = WORLDS_DIR) -> list[str]:
    """The scenes in a folder, in Table 3.1 order (scenes outside the table last, by name)."""
    entries = []
    for path in sorted(worlds_dir.glob("*.yaml")):
        data = _read_file(path)
        entries.append((data.table_scene or 99, data.name))
    return [name for _, name in sorted(entries)]


def _read_file(path: Path) -> SceneFile:
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SceneError(f"{path}: {exc}") from exc
    try:
        return SceneFile.model_validate(raw)
    except ValidationError as exc:
        raise SceneError(f"{path}: {exc}") from exc


def load_scene(name: str | Path, worlds_dir: Path = WORLDS_DIR) -> Scene:
    """Load a scene by name (``one_chair``) or path, following ``extends``."""
    path = Path(name) if str(name).endswith(".yaml") else worlds_dir / f"{name}.yaml"
    chain: list[SceneFile] = []
    seen: set[Path] = set()
    while True:
        if path in seen:
            raise SceneError(f"{path}: extends chain loops")
        seen.add(path)
        if not path.is_file():
            raise SceneError(f"{path}: no such scene file")
        data = _read_file(path)
        chain.append(data)
        if data.extends is None:
            break
        path = path.parent / f"{data.extends}.yaml"
    top = chain[0]

    def inherited(field: str, default: float | Point) -> object:
        for item in chain:
            value = getattr(item, field)
            if value is not None:
                return value
        return default

    prims: list[AnyPrimitive] = []
    for item in reversed(chain):
        prims.extend(item.objects)
    labels = [p.label for p in prims]
    duplicates = sorted({x for x in labels if labels.count(x) > 1 and x != "wall"})
    if duplicates:
        raise SceneError(f"{top.name}: duplicate labels {duplicates}")
    center = inherited("center", (0.0, 0.0))
    radius = inherited("circle_radius_m", 1.5)
    first = inherited("first_angle_deg", -90.0)
    assert isinstance(center, tuple)
    assert isinstance(radius, float)
    assert isinstance(first, float)
    return Scene(
        top.name, top.description, top.table_scene, center, radius, first, tuple(prims), top.suite
    )


def _box_corners(center: Point, size: tuple[float, float], angle_deg: float) -> FloatArray:
    hx, hy = size[0] / 2.0, size[1] / 2.0
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return Pose2D(center[0], center[1], math.radians(angle_deg)).apply(local)


def _arc_extremes(center: Point, radius: float, start: float, span: float) -> FloatArray:
    """The arc's end points and the axis-extreme points it passes: its bounding box."""
    first = start % (2.0 * math.pi)
    angles = [start, start + span]
    angles += [k * math.pi / 2 for k in range(9) if 0.0 <= k * math.pi / 2 - first <= span]
    a = np.array(angles)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=1)


@dataclass(frozen=True, eq=False)
class Geometry:
    """A scene flattened for the kernels. Label ids index ``labels``."""

    labels: tuple[str, ...]
    visible_segments: FloatArray
    visible_circles: FloatArray
    solid_segments: FloatArray
    solid_circles: FloatArray
    visible_arcs: FloatArray
    solid_arcs: FloatArray
    polygons: tuple[FloatArray, ...]
    """Closed outlines (boxes, filled polylines) whose inside nobody can see."""
    discs: FloatArray
    """Circles (cx, cy, r) whose inside nobody can see."""
    bounds: tuple[float, float, float, float]
    """xmin, ymin, xmax, ymax of all geometry."""


def compile_scene(scene: Scene) -> Geometry:
    """Flatten primitives into segment, circle and arc arrays for ray casting and collisions."""
    labels: list[str] = []
    vis_seg: list[list[float]] = []
    vis_circ: list[list[float]] = []
    sol_seg: list[list[float]] = []
    sol_circ: list[list[float]] = []
    vis_arc: list[list[float]] = []
    sol_arc: list[list[float]] = []
    extremes: list[FloatArray] = []
    polygons: list[FloatArray] = []
    discs: list[list[float]] = []

    def label_id(label: str) -> float:
        if label not in labels:
            labels.append(label)
        return float(labels.index(label))

    def add_chain(points: FloatArray, closed: bool, lid: float, vis: bool, sol: bool) -> None:
        pts = np.vstack([points, points[:1]]) if closed else points
        for p, q in itertools.pairwise(pts):
            row = [p[0], p[1], q[0], q[1], lid]
            if vis:
                vis_seg.append(row)
            if sol:
                sol_seg.append(row)

    def add_circle(c: FloatArray | Point, r: float, lid: float, vis: bool, sol: bool) -> None:
        row = [float(c[0]), float(c[1]), r, lid]
        if vis:
            vis_circ.append(row)
        if sol:
            sol_circ.append(row)
        discs.append(row[:3])

    for prim in scene.primitives:
        lid = label_id(prim.label)
        vis, sol = prim.visible, prim.solid
        if isinstance(prim, Segment):
            add_chain(np.array([prim.a, prim.b], dtype=np.float64), False, lid, vis, sol)
        elif isinstance(prim, Polyline):
            pts = np.array(prim.points, dtype=np.float64)
            add_chain(pts, prim.closed, lid, vis, sol)
            if prim.closed and prim.filled:
                polygons.append(pts)
        elif isinstance(prim, Box):
            corners = _box_corners(prim.center, prim.size, prim.angle_deg)
            add_chain(corners, True, lid, vis, sol)
            polygons.append(corners)
        elif isinstance(prim, Circle):
            add_circle(prim.center, prim.radius, lid, vis, sol)
        elif isinstance(prim, Arc):
            start = math.radians(prim.start_deg)
            span = math.radians(prim.end_deg - prim.start_deg)
            row = [prim.center[0], prim.center[1], prim.radius, start, span, lid]
            if vis:
                vis_arc.append(row)
            if sol:
                sol_arc.append(row)
            extremes.append(_arc_extremes(prim.center, prim.radius, start, span))
        else:
            # The legs stand at the corners of the seat, whose outline stops the robot.
            s = prim.leg_spacing
            corners = _box_corners(prim.center, (s, s), prim.angle_deg)
            for leg in corners:
                add_circle(leg, prim.leg_radius, lid, vis, sol)
            if prim.post_radius > 0.0:
                add_circle(prim.center, prim.post_radius, lid, vis, False)
            add_chain(corners, True, lid, False, sol)

    def arr(rows: list[list[float]], width: int) -> FloatArray:
        return np.array(rows, dtype=np.float64).reshape(-1, width)

    all_pts = [arr(vis_seg + sol_seg, 5)[:, :4].reshape(-1, 2), *extremes]
    for c in arr(vis_circ + sol_circ, 4):
        all_pts.append(np.array([[c[0] - c[2], c[1] - c[2]], [c[0] + c[2], c[1] + c[2]]]))
    pts = np.vstack(all_pts)
    if len(pts) == 0:
        raise SceneError(f"{scene.name}: no geometry")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return Geometry(
        tuple(labels),
        arr(vis_seg, 5),
        arr(vis_circ, 4),
        arr(sol_seg, 5),
        arr(sol_circ, 4),
        arr(vis_arc, 6),
        arr(sol_arc, 6),
        tuple(polygons),
        arr(discs, 3),
        (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
    )


def start_poses(
    center: Point, n: int, radius_m: float = 1.5, first_angle_deg: float = -90.0
) -> list[Pose2D]:
    """N robots equally spaced on a circle about the centre, facing counter-clockwise.

    The tangential heading keeps the centre on each robot's left, where the report's
    Kinect looks (§3.1, Fig. 3.2).
    """
    if n < 1:
        raise ValueError("at least one robot")
    poses = []
    for i in range(n):
        phi = math.radians(first_angle_deg) + 2.0 * math.pi * i / n
        poses.append(
            Pose2D(
                center[0] + radius_m * math.cos(phi),
                center[1] + radius_m * math.sin(phi),
                math.atan2(math.cos(phi), -math.sin(phi)),
            )
        )
    return poses


def clicked_centers(center: Point, n: int, sigma_m: float = 0.03, seed: int = 0) -> FloatArray:
    """Where each robot's operator clicked the scene centre, in world coordinates (n, 2).

    The report's centre is given by hand on each robot's map (§3.2, *clicked_point*); the
    click misses by an isotropic Gaussian error of ``sigma_m`` per axis.
    """
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 7])))
    return np.asarray(center, dtype=np.float64) + rng.normal(0.0, sigma_m, size=(n, 2))


def robot_names(n: int) -> list[str]:
    return [ROBOT_NAMES[i] if i < len(ROBOT_NAMES) else f"robot{i + 1}" for i in range(n)]
