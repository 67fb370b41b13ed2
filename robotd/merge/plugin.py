"""The merge plugin: merges our map with the peers' maps whenever one changes (§3.3, §3.2.4).

The work runs in the daemon's process pool, one cycle at a time
(robotd/merge/worker.py); inputs arriving during a cycle only replace each other, so the
next cycle starts from the newest maps. A refused input leaves the merge without that map
(its pairs), counted by robot and reason on ``merge_rejected``; the other maps go on
merging. The merge in use is kept in the state store (``merge``): a restarted daemon uses
it again at once.

Shared merges (issue 18): every robot's merge in use travels to its peers with its result;
one robot per merged group searches (the first by name that nobody before it covers), the
others verify its merge on their own maps and use the same rotations.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import math
import time

from robotd.center.core import depart_owner
from robotd.config import RobotConfig
from robotd.limits import OutOfBounds
from robotd.log import Throttle
from robotd.merge.config import MergeConfig
from robotd.merge.evidence import Band, widen_band
from robotd.merge.params import params_from
from robotd.merge.verify import MergeOutcome
from robotd.merge.worker import (
    MapInput,
    MergeTracker,
    Shared,
    change_of,
    compute_merge,
    in_our_frame,
    intake,
    leader,
    news,
    verify_shared,
)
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

SUMMARY_PERIOD_S = 60.0
"""One info line about the cycles per this period; every change of the merge in use is
one more."""
STATE_NAME = "merge"
"""The state store's piece: the merge in use (peer name → rotation, radians)."""
WARN_PERIOD_S = 60.0
"""A warning that can repeat every cycle is written once per this."""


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
        """The merge in use as last logged: refinements within worker.AGREE_TOL are not news."""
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

    async def _next_input(self) -> None:
        """Until an input changes; or, while a first merge or new peers wait for their
        confirmation (:attr:`MergeTracker.extending`), until ``confirm_hold_s`` passed
        without one: the cycle then runs again on the same maps (and the robot band as it
        is now). A contradicting merge is not: changing the merge in use takes new maps."""
        if not self.tracker.extending:
            await self._dirty.wait()
            return
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self.cfg.confirm_hold_s):
                await self._dirty.wait()

    async def _compute(self, ctx: PluginContext) -> None:
        while True:
            await self._next_input()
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
