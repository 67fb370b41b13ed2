"""The centre broadcaster (the report's center_broadcaster node, §3.2.4, Fig. 3.10).

It owns the robot's frame tree: ``map → center`` at the operator's scene centre (same
rotation as ``map``), ``center → depart`` (the reference point θ = 0, set where the robot was
when the centre became known), ``map → base_link`` from SLAM, and for each peer
``center → center/<peer>`` rotated by the merge in use (zero until the first accepted
merge), with ``base_link/<peer>`` and ``depart/<peer>`` under it as the peer reported them.
After the first accepted merge every robot adopts the depart point of the merge's
``depart_owner`` (:func:`depart_owner`: one rule on the merged set; robots that share
their merges use the same set, so they name the same owner), so that (d, θ) names the same
place on every robot. The adopted point is
held while later merges refine the rotation by less than ``ADOPT_TOL``: a depart point that
wandered with every merge would shift every goal under the planner's feet.

The centre and our own depart point are kept in the robot's state store (``center``), so
a restarted daemon publishes them at once, without the operator clicking again; the
adopted depart comes back with the merge in use and the owner's next peer state.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from robotd.frames import (
    BASE_LINK,
    CENTER,
    DEPART,
    MAP,
    FrameTree,
    Pose2D,
    depart_pose,
    peer_frame,
    wrap_angle,
)
from robotd.messages import (
    MergeResult,
    PeerState,
    PoseStamped,
    SceneCenter,
)


def depart_owner(robot: str, merged: Iterable[str]) -> str:
    """Whose depart point is the common one (§3.2.4): the first name, in sorted order, of
    ``robot`` and the robots merged with it. One rule on the merged set alone, so every
    robot using the same merge (shared merges, robotd/merge/worker.py) names the same
    owner, whatever order it heard of them in."""
    return min([robot, *merged])


ADOPT_TOL = math.radians(2.0)
"""A merge that moves the owner's rotation by more than this moves the adopted depart."""


@dataclass
class CenterState:
    """Pure state of the broadcaster; each ``on_*`` returns whether the tree changed."""

    robot: str
    center: tuple[float, float] | None = None
    own_depart_map: Pose2D | None = None
    """Our own depart point, in the map frame (kept so a recentre keeps its place)."""
    base_in_map: Pose2D | None = None
    peers: dict[str, PeerState] = field(default_factory=dict)
    rotations: dict[str, float] = field(default_factory=dict)
    depart_owner: str | None = None
    adopted: tuple[str, float, Pose2D] | None = None
    """(owner, rotation used, owner's depart in its centre frame) of the adopted depart."""

    def on_center(self, msg: SceneCenter) -> bool:
        self.center = (msg.x, msg.y)
        self._maybe_set_depart()
        return True

    def on_pose(self, msg: PoseStamped) -> bool:
        self.base_in_map = msg.pose
        self._maybe_set_depart()
        return True

    def on_peer(self, msg: PeerState) -> bool:
        self.peers[msg.name] = msg
        self._adopt()
        return True

    def on_merge(self, msg: MergeResult) -> bool:
        if msg.current is None:
            return False
        self.rotations = dict(msg.current)
        if msg.depart_owner is not None:
            self.depart_owner = msg.depart_owner
        self._adopt()
        return True

    def _adopt(self) -> None:
        owner = self.depart_owner
        if not owner or owner == self.robot:
            self.adopted = None
            return
        rotation = self.rotations.get(owner)
        peer = self.peers.get(owner)
        if rotation is None or peer is None or peer.depart is None:
            return  # keep what we had until the owner's data is back
        held = self.adopted
        if (
            held is None
            or held[0] != owner
            or abs(wrap_angle(rotation - held[1])) > ADOPT_TOL
            or not peer.depart.is_close(held[2], 1e-6)
        ):
            self.adopted = (owner, rotation, peer.depart)

    def _maybe_set_depart(self) -> None:
        if self.own_depart_map is None and self.center and self.base_in_map is not None:
            center = Pose2D(self.center[0], self.center[1], 0.0)
            robot_in_center = center.inverse() @ self.base_in_map
            self.own_depart_map = center @ depart_pose(robot_in_center)

    def depart_in_center(self) -> Pose2D | None:
        """The depart point in use: the owner's once a merge named one, else our own."""
        if self.adopted is not None:
            _, rotation, depart = self.adopted
            return Pose2D(0.0, 0.0, rotation) @ depart
        if self.own_depart_map is None or self.center is None:
            return None
        center = Pose2D(self.center[0], self.center[1], 0.0)
        own = center.inverse() @ self.own_depart_map
        # Re-aim at the (possibly re-clicked) centre, keeping the point where it was.
        return depart_pose(own)

    def persisted(self) -> dict[str, Any] | None:
        """What a restart needs: the centre and our depart point (map frame); None before
        the centre is known."""
        if self.center is None:
            return None
        depart = self.own_depart_map
        return {
            "center": list(self.center),
            "depart": None if depart is None else [depart.x, depart.y, depart.theta],
        }

    def restore(self, saved: dict[str, Any]) -> None:
        """Take back what :meth:`persisted` returned; ValueError if it is not that."""
        center, depart = saved.get("center"), saved.get("depart")
        values = [*(center or []), *(depart or [])]
        if (
            not isinstance(center, list)
            or len(center) != 2
            or not (depart is None or (isinstance(depart, list) and len(depart) == 3))
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)
        ):
            raise ValueError(f"not a saved centre: {saved!r}")
        self.center = (float(center[0]), float(center[1]))
        if depart is not None:
            self.own_depart_map = Pose2D(*(float(v) for v in depart))

    def tree(self) -> FrameTree:
        tree = FrameTree()
        if self.base_in_map is not None:
            tree = tree.with_edge(MAP, BASE_LINK, self.base_in_map)
        if self.center is None:
            return tree
        tree = tree.with_edge(MAP, CENTER, Pose2D(self.center[0], self.center[1], 0.0))
        depart = self.depart_in_center()
        if depart is not None:
            tree = tree.with_edge(CENTER, DEPART, depart)
        for name, peer in sorted(self.peers.items()):
            peer_center = peer_frame(CENTER, name)
            tree = tree.with_edge(
                CENTER, peer_center, Pose2D(0.0, 0.0, self.rotations.get(name, 0.0))
            )
            if peer.pose is not None:
                tree = tree.with_edge(peer_center, peer_frame(BASE_LINK, name), peer.pose)
            if peer.depart is not None:
                tree = tree.with_edge(peer_center, peer_frame(DEPART, name), peer.depart)
        return tree
