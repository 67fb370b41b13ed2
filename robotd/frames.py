"""Planar rigid transforms, the report's frame tree (Fig. 3.10) and circle coordinates (§3.2).

A ``Pose2D`` named ``T_a_b`` is the pose of frame ``b`` expressed in frame ``a``: it maps
points given in ``b`` to ``a`` (``p_a = T_a_b.apply(p_b)``) and composes as
``T_a_c = T_a_b @ T_b_c``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from robotd.arrays import FloatArray


def wrap_angle(angle: float) -> float:
    """Wrap an angle to [-π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A rigid transform of the plane: translation (x, y) in metres, rotation theta in radians."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    @classmethod
    def identity(cls) -> Pose2D:
        return cls()

    def __matmul__(self, other: Pose2D) -> Pose2D:
        return self.compose(other)

    def compose(self, other: Pose2D) -> Pose2D:
        """``self ∘ other``: first ``other``, then ``self``."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.theta + other.theta),
        )

    def inverse(self) -> Pose2D:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(-c * self.x - s * self.y, s * self.x - c * self.y, wrap_angle(-self.theta))

    def apply(self, points: npt.ArrayLike) -> FloatArray:
        """Map an (N, 2) array (or one (2,) point) from this pose's child frame to its parent."""
        p = np.asarray(points, dtype=np.float64)
        c, s = math.cos(self.theta), math.sin(self.theta)
        rot = np.array([[c, -s], [s, c]])
        out: FloatArray = p @ rot.T + np.array([self.x, self.y])
        return out

    def as_array(self) -> FloatArray:
        return np.array([self.x, self.y, self.theta])

    def is_close(self, other: Pose2D, tol: float = 1e-9) -> bool:
        return (
            abs(self.x - other.x) <= tol
            and abs(self.y - other.y) <= tol
            and abs(wrap_angle(self.theta - other.theta)) <= tol
        )


# Frame names of the report (§3.2, Fig. 3.10).
MAP = "map"
CENTER = "center"
DEPART = "depart"
BASE_LINK = "base_link"


def peer_frame(frame: str, peer: str) -> str:
    """Name of a peer's frame in our tree: ``center/nevers``, ``base_link/nevers``..."""
    return f"{frame}/{peer}"


class FrameError(LookupError):
    """A lookup between frames that are not connected in the tree."""


@dataclass(frozen=True)
class FrameTree:
    """An immutable tree of frames; each edge stores ``T_parent_child``.

    Immutable so that a snapshot can be published on the bus and read by any plugin without
    locks; ``with_edge`` returns a new tree.
    """

    edges: Mapping[str, tuple[str, Pose2D]] = field(default_factory=dict)
    root: str = MAP

    def with_edge(self, parent: str, child: str, pose: Pose2D) -> FrameTree:
        """A tree where ``child`` hangs under ``parent`` at ``pose`` (replacing any old edge)."""
        if child == self.root:
            raise FrameError(f"the root frame {self.root!r} cannot have a parent")
        ancestor: str | None = parent
        while ancestor is not None:
            if ancestor == child:
                raise FrameError(f"edge {parent} -> {child} would make a cycle")
            ancestor = self.edges[ancestor][0] if ancestor in self.edges else None
        new = dict(self.edges)
        new[child] = (parent, pose)
        return FrameTree(new, self.root)

    def without(self, frames: Iterable[str]) -> FrameTree:
        drop = set(frames)
        return FrameTree({k: v for k, v in self.edges.items() if k not in drop}, self.root)

    def __contains__(self, frame: object) -> bool:
        return frame == self.root or frame in self.edges

    def frames(self) -> list[str]:
        return [self.root, *self.edges]

    def _to_root(self, frame: str) -> tuple[str, Pose2D]:
        """Pose of ``frame`` in the topmost ancestor it reaches, and that ancestor's name."""
        pose = Pose2D()
        seen = 0
        while frame in self.edges:
            parent, edge = self.edges[frame]
            pose = edge @ pose
            frame = parent
            seen += 1
            if seen > len(self.edges):  # pragma: no cover - with_edge forbids cycles
                raise FrameError("cycle in frame tree")
        return frame, pose

    def lookup(self, target: str, source: str) -> Pose2D:
        """``T_target_source``: the pose of ``source`` expressed in ``target``."""
        for name in (target, source):
            if name not in self:
                raise FrameError(f"unknown frame {name!r}")
        top_t, t_pose = self._to_root(target)
        top_s, s_pose = self._to_root(source)
        if top_t != top_s:
            raise FrameError(f"frames {target!r} and {source!r} are not connected")
        return t_pose.inverse() @ s_pose


def circle_coordinates(robot_in_center: Pose2D, depart_in_center: Pose2D) -> tuple[float, float]:
    """(d, θ) of a robot on its circle about the centre (§3.2, Fig. 3.3).

    d is the distance to the centre; θ is the angle at the centre from the depart point to the
    robot, positive when the robot is to the right of ``depart`` (whose x axis points at the
    centre), i.e. counter-clockwise about the centre.
    """
    ux, uy = depart_in_center.x, depart_in_center.y
    wx, wy = robot_in_center.x, robot_in_center.y
    d = math.hypot(wx, wy)
    theta = math.atan2(ux * wy - uy * wx, ux * wx + uy * wy)
    return d, theta


def circle_point(d: float, theta: float, depart_in_center: Pose2D) -> tuple[float, float]:
    """Inverse of :func:`circle_coordinates`: the point of the centre frame at (d, θ)."""
    base = math.atan2(depart_in_center.y, depart_in_center.x)
    return d * math.cos(base + theta), d * math.sin(base + theta)


def depart_pose(robot_in_center: Pose2D) -> Pose2D:
    """The depart frame at a robot's position, its x axis pointing at the centre (θ = 0)."""
    return Pose2D(
        robot_in_center.x,
        robot_in_center.y,
        math.atan2(-robot_in_center.y, -robot_in_center.x),
    )
