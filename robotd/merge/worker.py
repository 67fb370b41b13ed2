"""The merge plugin: merges our map with the peers' maps whenever one changes (§3.3, §3.2.4).

The work runs in the daemon's process pool, one cycle at a time; inputs arriving during a
cycle only replace each other, so the next cycle starts from the newest maps. A rejected
hypothesis never unsets the merge in use (the report: "several rejections between two
correctly validated alignments have no consequences"), and what would change it must be
accepted ``confirmations`` times in a row first (:class:`MergeTracker`).

Every map and centre entering the merge, ours and the peers', is checked against what is
physically possible (robotd/limits.py) and cut to the merge's window about its centre
(:func:`merge_window`), which bounds the memory and time of a cycle whatever a peer sends.
A refused input leaves the merge without that map (its pairs), counted by robot and
reason on ``merge_rejected``; the other maps go on merging.
The merge in use is kept in the state store (``merge``): a restarted daemon uses it again
at once.

Shared merges (issue 18): every robot's merge in use travels to its peers with its result.
A peer's merge that names us is brought into our frame (:func:`in_our_frame`) and, when it
would tell us something (our first merge, more robots, or a refinement by a robot whose name
sorts before ours), verified on our own maps (:func:`robotd.merge.verify.verify_merge`,
verification only, a few times cheaper than a search) and adopted at once if it passes.
A robot whose merge in use already covers every map it holds, and agrees with that of a
connected peer whose name sorts before its own, follows it: it verifies instead of
searching. So one robot per merged group searches (the first by name that nobody before it
covers), the others follow its merge, and all of them use the same rotations.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import math
import time
from dataclasses import dataclass

from robotd.center.core import depart_owner
from robotd.config import RobotConfig
from robotd.frames import Pose2D, wrap_angle
from robotd.limits import LimitsConfig, OutOfBounds, check_center, check_map, map_box
from robotd.log import Throttle
from robotd.merge.config import MergeConfig
from robotd.merge.evidence import Band, widen_band
from robotd.merge.grid import GridMap
from robotd.merge.params import MergeParams, params_from
from robotd.merge.verify import MergeOutcome, merge, verify_merge
from robotd.messages import (
    CENTER,
    MAP,
    MERGE,
    MERGE_REJECTED,
    PEER_STATE,
    POSE,
    MergeResult,
    OccupancyGrid,
    PeerState,
    Rejections,
)
from robotd.plugins import Plugin, PluginContext
from robotd.state import StateError

AGREE_TOL = math.radians(2.0)
"""Two merges agree when every common peer's rotation differs by at most this."""
TURN_TOL = math.radians(20.0)
"""Two merges turn a peer by a symmetry angle when its rotations differ by one within this
(at most a quarter of the angle)."""
SUMMARY_PERIOD_S = 60.0
"""One info line about the cycles per this period; every change of the merge in use is
one more."""
STATE_NAME = "merge"
"""The state store's piece: the merge in use (peer name → rotation, radians)."""


MapInput = tuple[str, OccupancyGrid, tuple[float, float]]
"""A robot's name, map and centre (map frame)."""
WARN_PERIOD_S = 60.0
"""A warning that can repeat every cycle is written once per this."""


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

    def adopt(self, rotations: dict[str, float]) -> dict[str, float]:
        """Take a verified shared merge (:func:`news`: it agrees with the merge in use)."""
        self.current = {**(self.current or {}), **rotations}
        self.pending, self.pending_wins = None, 0
        return self.current


class MergePlugin(Plugin[MergeConfig]):
    """Merge cycles in the process pool; the merge in use, shared with the peers.

    Reads ``map``, ``center``, ``peer_state``. Publishes ``merge``, ``merge_rejected``.
    """

    name = "merge"
    section = "merge"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg = self.config
        self.limits = robot.limits
        self.params = params_from(self.cfg)
        self.tracker = (
            MergeTracker(1, 0)  # the report: every accept is taken
            if self.cfg.profile == "report"
            else MergeTracker(self.cfg.confirmations, self.cfg.flip_switch)
        )
        self._in_use_logged: dict[str, float] | None = None
        """The merge in use as last logged: refinements within AGREE_TOL are not news."""
        self._throttle = Throttle(SUMMARY_PERIOD_S)
        self._since_summary: list[MergeOutcome] = []
        self._own: OccupancyGrid | None = None
        self._center: tuple[float, float] | None = None
        self._peers: dict[str, PeerState] = {}
        """The latest input seen from each peer, used or refused."""
        self._usable: dict[str, MapInput] = {}
        """The peers' inputs that passed :func:`intake`, windowed."""
        self._shared: dict[str, dict[str, float]] = {}
        """The merge in use of each connected peer, as it sent it (its frame)."""
        self.searched = 0
        """Cycles that searched; the others verified a shared merge (or had nothing to do)."""
        self.verified = 0
        """Cycles that verified a shared merge."""
        self.rejected: dict[str, collections.Counter[str]] = {}
        """Inputs refused at the intake, by robot (ours too) and reason."""
        self._refusing: dict[str, str] = {}
        """Robots whose latest input was refused, and why (logged once per change)."""
        self._warnings = Throttle(WARN_PERIOD_S)
        self._dirty = asyncio.Event()
        self._revision = 0
        self.cycles: collections.deque[int] = collections.deque(maxlen=64)
        """Input revision each cycle started from (for tests and the log)."""
        self.history: collections.deque[tuple[int, MergeResult]] = collections.deque(maxlen=16)
        """The last results published, with the input revision each was computed from."""
        self._saved: dict[str, float] | None = None
        """The merge in use as last saved (or restored)."""
        self.band: Band | None = None
        """Distances from the centre at which we or a peer have been: the other robots are
        in every map there, and no symmetry evidence (robotd/merge/evidence.py)."""

    def _changed(self) -> None:
        self._revision += 1
        self._dirty.set()

    async def _watch_map(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(MAP, mode="latest", replay_latest=True) as sub:
            async for grid in sub:
                if grid is not self._own:
                    self._own = grid
                    self._changed()

    async def _watch_pose(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(POSE, mode="latest") as sub:
            async for p in sub:
                if self._center is not None:
                    d = math.hypot(p.pose.x - self._center[0], p.pose.y - self._center[1])
                    self._widen(d)

    def _widen(self, distance: float) -> None:
        """Take a robot's distance from the centre into the robot band (a finite one)."""
        if math.isfinite(distance):
            self.band = widen_band(self.band, distance)

    async def _watch_center(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(CENTER, mode="latest", replay_latest=True) as sub:
            async for c in sub:
                if (c.x, c.y) != self._center:
                    self._center = (c.x, c.y)
                    self._changed()

    async def _watch_peers(self, ctx: PluginContext) -> None:
        # replay: a peer heard before this plugin subscribed is not lost
        with ctx.bus.subscribe(PEER_STATE, mode="queue", maxsize=256, replay_latest=True) as sub:
            async for st in sub:
                self._take_shared(st)
                if st.pose is not None:  # the peer's centre frame
                    self._widen(math.hypot(st.pose.x, st.pose.y))
                old = self._peers.get(st.name)
                if st.map is None or st.center is None:
                    continue
                if old is not None and old.map is st.map and old.center == st.center:
                    continue
                self._peers[st.name] = st
                try:
                    window = intake(self.limits, st.name, st.map, st.center)
                except OutOfBounds as exc:
                    self._refuse(ctx, st.name, exc)
                    if self._usable.pop(st.name, None) is not None:
                        self._changed()
                    continue
                self._accept(ctx, st.name)
                self._usable[st.name] = (st.name, window, st.center)
                self._changed()

    def _take_shared(self, st: PeerState) -> None:
        """Keep a connected peer's merge in use; a new one starts a cycle (it may be news)."""
        theirs = None if not st.connected or st.merge is None else st.merge.current
        if theirs is None:
            self._shared.pop(st.name, None)
        elif theirs != self._shared.get(st.name):
            self._shared[st.name] = dict(theirs)
            self._changed()

    def shared(self) -> list[Shared]:
        """The connected peers' merges in use that name us, in our frame, cut to the robots
        whose maps we hold (there is nothing to verify the others on)."""
        out = []
        for peer, theirs in sorted(self._shared.items()):
            ours = in_our_frame(self.robot.name, peer, theirs)
            if ours is None:
                continue
            cut = {k: v for k, v in ours.items() if k in self._usable}
            if cut:
                out.append(Shared(peer, cut))
        return out

    def _refuse(self, ctx: PluginContext, name: str, exc: OutOfBounds) -> None:
        """Count a refused input; say so when a robot's inputs start being refused, or for
        another reason (not at every refusal)."""
        self.rejected.setdefault(name, collections.Counter())[exc.reason] += 1
        if self._refusing.get(name) != exc.reason:
            self._refusing[name] = exc.reason
            ctx.log.warning("merge.input_refused", robot=name, reason=exc.reason, detail=str(exc))
        ctx.bus.publish(
            MERGE_REJECTED,
            Rejections(time.monotonic(), {k: dict(v) for k, v in self.rejected.items()}),
        )

    def _accept(self, ctx: PluginContext, name: str) -> None:
        if self._refusing.pop(name, None) is not None:
            ctx.log.info("merge.input_accepted", robot=name, refused=self.rejected[name].total())

    def inputs(self, ctx: PluginContext) -> tuple[MapInput, list[MapInput]] | None:
        """Our map and the usable peers' maps, windowed, or None while something is missing
        (or our own input is refused)."""
        if self._own is None or self._center is None or not self._usable:
            return None
        try:
            own = intake(self.limits, self.robot.name, self._own, self._center)
        except OutOfBounds as exc:
            self._refuse(ctx, self.robot.name, exc)
            return None
        self._accept(ctx, self.robot.name)
        return (self.robot.name, own, self._center), [v for _, v in sorted(self._usable.items())]

    def result(self, out: MergeOutcome, shared: Shared | None = None) -> MergeResult:
        """The message for one cycle (a search, or the verification of ``shared``, adopted if
        it passed); the lead of the common depart point follows from the merged set by
        :func:`robotd.center.core.depart_owner`."""
        if shared is None:
            margin = out.scores.get("flip_margin", 0.0)
            order = int(out.scores.get("symmetry_order", 2))
            current = self.tracker.update(out.accepted, out.rotations, margin, order)
        elif out.accepted:
            current = self.tracker.adopt(shared.rotations)
        else:
            current = self.tracker.current
        owner = depart_owner(self.robot.name, current) if current is not None else None
        return MergeResult(
            stamp=time.monotonic(),
            accepted=out.accepted,
            rotations=dict(out.rotations),
            scores=dict(out.scores),
            method=self.params.method,
            order=out.order,
            compute_ms=out.compute_ms,
            current=None if current is None else dict(current),
            depart_owner=owner,
        )

    def _restore(self, ctx: PluginContext) -> None:
        """Put the saved merge back in use and publish it, before any cycle ran."""
        try:
            saved = ctx.store.load_json(STATE_NAME)
        except StateError as exc:
            ctx.log.warning("saved merge unusable: starting without it", error=str(exc))
            return
        current = None if saved is None else saved.get("current")
        if not isinstance(current, dict) or not current:
            return
        if not all(
            isinstance(k, str) and isinstance(v, (int, float)) and math.isfinite(v)
            for k, v in current.items()
        ):
            ctx.log.warning("saved merge unusable: starting without it", saved=saved)
            return
        self.tracker.current = {k: float(v) for k, v in current.items()}
        self._saved = dict(self.tracker.current)
        ctx.log.info("merge restored", peers=sorted(current))
        owner = depart_owner(self.robot.name, current)
        ctx.bus.publish(
            MERGE,
            MergeResult(
                time.monotonic(), False, {}, {}, self.params.method, "restored", 0.0,
                dict(self.tracker.current), owner,
            ),
        )  # fmt: skip

    def _save(self, ctx: PluginContext, current: dict[str, float] | None) -> None:
        """Keep the merge in use; synced to disk when its peers change (a refinement only
        has to outlive the process)."""
        if current is None or current == self._saved:
            return
        durable = self._saved is None or self._saved.keys() != current.keys()
        try:
            ctx.store.save_json(STATE_NAME, {"current": current}, durable=durable)
        except OSError as exc:
            ctx.log.warning("cannot save the merge", error=str(exc))
            return
        self._saved = dict(current)

    async def _compute(self, ctx: PluginContext) -> None:
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            got = self.inputs(ctx)
            if got is None:
                continue
            self.cycles.append(self._revision)
            res = await self._verify_shared(ctx, *got)
            if res is None:
                self.searched += 1
                res = await self._search(ctx, *got)
            self.history.append((self.cycles[-1], res))
            ctx.bus.publish(MERGE, res)
            self._save(ctx, res.current)

    async def _verify_shared(
        self, ctx: PluginContext, own: MapInput, peers: list[MapInput]
    ) -> MergeResult | None:
        """Verify the shared merge worth it: the leader's (:func:`leader`), or one that is
        :func:`news`. None when the cycle must search: nothing to follow, the shared merge
        failed, or it was news from a robot we do not follow (we adopted it; the next cycle
        searches on from it)."""
        if self.cfg.profile == "report" or not self.cfg.share:
            return None
        shared = self.shared()
        cur = self.tracker.current
        lead = leader(self.robot.name, cur, set(self._usable), shared)
        fresh = [s for s in shared if news(self.robot.name, cur, s)]
        pick = lead or (max(fresh, key=lambda s: len(s.rotations)) if fresh else None)
        if pick is None:
            return None
        maps = [p for p in peers if p[0] in pick.rotations]
        self.verified += 1
        try:
            out = await ctx.in_process(
                verify_shared, own, maps, pick.rotations, self.params, self.band
            )
        except ValueError as exc:
            out = MergeOutcome(False, {}, {}, "unusable map", str(exc), 0.0)
        out = dataclasses.replace(out, order=f"shared:{pick.peer}")
        if not out.accepted and lead is None:
            ctx.log.debug("shared merge refused", peer=pick.peer, reason=out.reason)
            return None
        res = self.result(out, pick)
        self.log_cycle(ctx, out, res)
        return res if out.accepted else None

    async def _search(
        self, ctx: PluginContext, own: MapInput, peers: list[MapInput]
    ) -> MergeResult:
        try:
            out = await ctx.in_process(compute_merge, own, peers, self.params, self.band)
        except ValueError as exc:  # an unusable map: a rejection, the merge in use stays
            if (held := self._warnings.allow("unusable")) is not None:
                ctx.log.warning("merge impossible", error=str(exc), suppressed=held)
            out = MergeOutcome(False, {}, {}, "unusable map", str(exc), 0.0)
        res = self.result(out)
        self.log_cycle(ctx, out, res)
        return res

    def log_cycle(self, ctx: PluginContext, out: MergeOutcome, res: MergeResult) -> None:
        """Every cycle at debug; one info line per change of the merge in use, and one per
        SUMMARY_PERIOD_S about the cycles (cycles run at map rate, ~1/s per peer)."""
        ctx.log.debug(
            "merge cycle", accepted=out.accepted, order=out.order, reason=out.reason,
            ms=round(out.compute_ms, 1), in_use=res.current is not None,
        )  # fmt: skip
        change = change_of(self._in_use_logged, res.current)
        if change is not None and res.current is not None:
            self._in_use_logged = dict(res.current)
            ctx.log.info(
                "merge in use", change=change, order=out.order,
                rotations_deg={k: round(math.degrees(v), 2) for k, v in res.current.items()},
                symmetry=int(out.scores.get("symmetry_order", 2)),
                margin=int(out.scores.get("flip_margin", 0)),
            )  # fmt: skip
        self._since_summary.append(out)
        if self._throttle.allow("summary") is not None:
            done = self._since_summary
            ms = sorted(o.compute_ms for o in done)
            ctx.log.info(
                "merge cycles", cycles=len(done), accepted=sum(o.accepted for o in done),
                ms_median=round(ms[len(ms) // 2], 1), in_use=res.current is not None,
                last_reason=out.reason,
            )  # fmt: skip
            self._since_summary = []

    async def run(self, ctx: PluginContext) -> None:
        if self._saved is None:  # once per daemon, not on a plugin restart
            self._restore(ctx)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._watch_map(ctx), name="merge-map")
            tg.create_task(self._watch_center(ctx), name="merge-center")
            tg.create_task(self._watch_pose(ctx), name="merge-pose")
            tg.create_task(self._watch_peers(ctx), name="merge-peers")
            tg.create_task(self._compute(ctx), name="merge-compute")
