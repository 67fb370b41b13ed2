"""The merge cycle and the merge in use: the pure parts of the merge plugin (§3.3, §3.2.4).

A cycle (:func:`compute_merge`, or :func:`verify_shared` for a peer's merge) runs in the
daemon's process pool on maps that passed :func:`intake`: every map and centre entering the
merge, ours and the peers', is checked against what is physically possible
(robotd/limits.py) and cut to the merge's window about its centre (:func:`merge_window`),
which bounds the memory and time of a cycle whatever a peer sends.

A rejected hypothesis never unsets the merge in use (the report: "several rejections
between two correctly validated alignments have no consequences"), and what would change it
must be accepted ``confirmations`` times in a row first (:class:`MergeTracker`).

Shared merges (issue 18): a peer's merge that names us is brought into our frame
(:func:`in_our_frame`); it is verified when it would tell us something (:func:`news`), and
a robot follows the merge of the first robot by name that covers every map it holds
(:func:`leader`) instead of searching. The plugin that wires this to the bus is
robotd/merge/plugin.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from robotd.frames import Pose2D, wrap_angle
from robotd.limits import LimitsConfig, OutOfBounds, check_center, check_map, map_box
from robotd.merge.evidence import Band
from robotd.merge.grid import GridMap
from robotd.merge.params import MergeParams
from robotd.merge.verify import MergeOutcome, merge, verify_merge
from robotd.messages import OccupancyGrid

AGREE_TOL = math.radians(2.0)
"""Two merges agree when every common peer's rotation differs by at most this."""
TURN_TOL = math.radians(20.0)
"""Two merges turn a peer by a symmetry angle when its rotations differ by one within this
(at most a quarter of the angle)."""


MapInput = tuple[str, OccupancyGrid, tuple[float, float]]
"""A robot's name, map and centre (map frame)."""


def merge_window(grid: OccupancyGrid, center: tuple[float, float], reach: float) -> OccupancyGrid:
    """The part of ``grid`` within ``reach`` of ``center`` along its axes (a view).

    The merge sizes its rasters by a map's extent from its centre, so this is what bounds
    them (robotd/limits.py ``merge_raster_cells``). A centre that far outside the grid
    leaves nothing: OutOfBounds.
    """
    res, o = grid.resolution, grid.origin
    c, s = math.cos(o.theta), math.sin(o.theta)
    dx, dy = center[0] - o.x, center[1] - o.y
    col, row = (c * dx + s * dy) / res, (-s * dx + c * dy) / res
    half = reach / res
    c0, c1 = max(0, math.floor(col - half)), min(grid.width, math.ceil(col + half))
    r0, r1 = max(0, math.floor(row - half)), min(grid.height, math.ceil(row + half))
    if c0 >= c1 or r0 >= r1:
        raise OutOfBounds("center_outside_map", f"no cell of the map within {reach:g} m")
    if (c0, r0, c1, r1) == (0, 0, grid.width, grid.height):
        return grid
    u, v = c0 * res, r0 * res
    origin = Pose2D(o.x + c * u - s * v, o.y + s * u + c * v, o.theta)
    return OccupancyGrid(grid.stamp, res, origin, grid.data[r0:r1, c0:c1], grid.version)


def intake(
    limits: LimitsConfig, name: str, grid: OccupancyGrid, center: tuple[float, float]
) -> OccupancyGrid:
    """A robot's map and centre as they enter the merge: within the limits (a resolution,
    a size, a centre on the map and its margin), cut to the merge's window."""
    check_map(limits, f"{name}'s map", grid)
    check_center(limits, f"{name}'s centre", *center, map_box(grid))
    return merge_window(grid, center, limits.merge_reach_m)


def compute_merge(
    own: MapInput, peers: list[MapInput], params: MergeParams, band: Band | None = None
) -> MergeOutcome:
    """One merge cycle (runs in the process pool): our map first, so rotations bring each
    peer into our frame; ``band``: where the robots have been (robotd/merge/evidence.py)."""
    maps = [GridMap.from_occupancy(grid, center, name) for name, grid, center in [own, *peers]]
    return merge(maps, params, band)


def verify_shared(
    own: MapInput,
    peers: list[MapInput],
    rotations: dict[str, float],
    params: MergeParams,
    band: Band | None = None,
) -> MergeOutcome:
    """Verification of a shared merge (runs in the process pool): ``rotations`` bring the
    peers of ``peers`` into our frame."""
    maps = [GridMap.from_occupancy(grid, center, name) for name, grid, center in [own, *peers]]
    return verify_merge(maps, rotations, params, band)


def in_our_frame(me: str, peer: str, theirs: dict[str, float]) -> dict[str, float] | None:
    """A peer's merge in use (its rotations of the others into its frame) as rotations into
    ours, or None if it does not name us: with ``p_peer = R(θ_me) p_me`` and
    ``p_peer = R(θ_k) p_k``, ``p_me = R(θ_k - θ_me) p_k`` and the peer's own is ``-θ_me``."""
    ours = theirs.get(me)
    if ours is None:
        return None
    out = {k: wrap_angle(v - ours) for k, v in theirs.items() if k != me}
    out[peer] = wrap_angle(-ours)
    return out


@dataclass(frozen=True)
class Shared:
    """A peer's merge in use in our frame, cut to the robots whose maps we hold."""

    peer: str
    rotations: dict[str, float]


def news(me: str, current: dict[str, float] | None, shared: Shared) -> bool:
    """Whether adopting ``shared`` would tell us something: our first merge, more robots
    in agreement with ours, or a refinement of ours by a robot whose name sorts before our
    own (the one the fleet follows). A contradicting merge is never news: changing a merge
    in use takes our own confirmed search (:class:`MergeTracker`)."""
    if current is None:
        return True
    if not agree(current, shared.rotations):
        return False
    if not shared.rotations.keys() <= current.keys():
        return True
    return (
        shared.peer < me
        and shared.rotations.keys() == current.keys()
        and any(abs(wrap_angle(shared.rotations[k] - v)) > 1e-9 for k, v in current.items())
    )


def leader(
    me: str, current: dict[str, float] | None, usable: set[str], shared: list[Shared]
) -> Shared | None:
    """The shared merge we follow instead of searching: that of the first robot by name,
    before us, whose merge covers every map we hold and agrees with ours (or any, before we
    have one); None: we search."""
    for s in sorted(shared, key=lambda s: s.peer):
        if s.peer >= me:
            break
        if s.rotations.keys() == usable and (
            current is None or (current.keys() <= usable and agree(current, s.rotations))
        ):
            return s
    return None


def change_of(old: dict[str, float] | None, new: dict[str, float] | None) -> str | None:
    """What a new merge in use changes of the old one, for the one log line a change
    deserves: ``first``, ``peers`` (added or dropped) or ``rotation`` (some peer moved by
    more than AGREE_TOL); None for a refinement within it, or no change."""
    if new is None or new == old:
        return None
    if old is None:
        return "first"
    if old.keys() != new.keys():
        return "peers"
    return None if agree(old, new) else "rotation"


def agree(a: dict[str, float], b: dict[str, float], tol: float = AGREE_TOL) -> bool:
    return all(abs(wrap_angle(a[k] - b[k])) <= tol for k in a.keys() & b.keys())


def turns(a: dict[str, float], b: dict[str, float], order: int = 2) -> bool:
    """Whether some common peer is turned between a and b by about a symmetry angle of a
    scene with ``order``-fold symmetry (180° for the report's room; 90° steps in a square
    room with four pillars ...)."""
    step = 2.0 * math.pi / order
    tol = min(TURN_TOL, step / 4.0)
    for k in a.keys() & b.keys():
        d = wrap_angle(b[k] - a[k])
        nearest = round(d / step) * step
        if nearest != 0.0 and abs(d - nearest) <= tol:
            return True
    return False


@dataclass
class MergeTracker:
    """Keeps the merge in use (``current``) across accepted and rejected hypotheses.

    Whatever would change it, its first rotations, a peer it does not have yet or a rotation
    contradicting it, must be accepted ``confirmations`` times in a row, agreeing with each
    other, before it is taken; an accepted refinement of it (the same peers, within 2°) is
    taken at once, and a rejection never unsets it. A change that turns a peer of the merge
    in use by a symmetry angle of the scene (180°, or 90°, 120° ... in a scene with more
    symmetry: ``order`` of the merge) must also win by ``flip_switch`` symmetry-breaking
    votes: in a symmetric scene the turn is the likely mistake, and the merge in use won its
    own confirmations.
    """

    confirmations: int = 2
    flip_switch: int = 12
    current: dict[str, float] | None = None
    pending: dict[str, float] | None = None
    pending_wins: int = 0

    def update(
        self,
        accepted: bool,
        rotations: dict[str, float],
        flip_margin: float = 0.0,
        order: int = 2,
    ) -> dict[str, float] | None:
        cur = self.current or {}
        if not accepted or (turns(cur, rotations, order) and flip_margin < self.flip_switch):
            self.pending, self.pending_wins = None, 0
            return self.current
        if self.current is not None and rotations.keys() <= cur.keys() and agree(cur, rotations):
            self.current = {**cur, **rotations}
            self.pending, self.pending_wins = None, 0
            return self.current
        same = self.pending is not None and self.pending.keys() == rotations.keys()
        if same and self.pending is not None and agree(self.pending, rotations):
            self.pending_wins += 1
        else:
            self.pending_wins = 1
        self.pending = dict(rotations)
        if self.pending_wins >= self.confirmations:
            self.current = {**cur, **rotations} if agree(cur, rotations) else dict(rotations)
            self.pending, self.pending_wins = None, 0
        return self.current

    @property
    def extending(self) -> bool:
        """An accept waits for its confirmation and contradicts nothing in use: a first
        merge, or new peers."""
        return self.pending is not None and agree(self.current or {}, self.pending)

    def adopt(self, rotations: dict[str, float]) -> dict[str, float]:
        """Take a verified shared merge (:func:`news`: it agrees with the merge in use)."""
        self.current = {**(self.current or {}), **rotations}
        self.pending, self.pending_wins = None, 0
        return self.current
