"""The merge plugin: merges our map with the peers' maps whenever one changes (§3.3, §3.2.4).

The work runs in the daemon's process pool, one cycle at a time; inputs arriving during a
cycle only replace each other, so the next cycle starts from the newest maps. A rejected
hypothesis never unsets the merge in use (the report: "several rejections between two
correctly validated alignments have no consequences"), and what would change it must be
accepted ``confirmations`` times in a row first (:class:`MergeTracker`). The merge in use is
kept in the state store (``merge``): a restarted daemon uses it again at once.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from dataclasses import dataclass

from robotd.config import MergeConfig, RobotConfig
from robotd.frames import wrap_angle
from robotd.merge.grid import GridMap
from robotd.merge.verify import MergeOutcome, MergeParams, merge, params_from
from robotd.messages import CENTER, MAP, MERGE, PEER_STATE, MergeResult, OccupancyGrid, PeerState
from robotd.plugins import Plugin, PluginContext
from robotd.state import StateError

AGREE_TOL = math.radians(2.0)
"""Two merges agree when every common peer's rotation differs by at most this."""
FLIP_TOL = math.radians(20.0)
"""Two merges flip a peer when its rotations differ by 180° within this."""
STATE_NAME = "merge"
"""The state store's piece: the merge in use (peer name → rotation, radians)."""


MapInput = tuple[str, OccupancyGrid, tuple[float, float]]
"""A robot's name, map and centre (map frame)."""


def compute_merge(own: MapInput, peers: list[MapInput], params: MergeParams) -> MergeOutcome:
    """One merge cycle (runs in the process pool): our map first, so rotations bring each
    peer into our frame."""
    maps = [GridMap.from_occupancy(grid, center, name) for name, grid, center in [own, *peers]]
    return merge(maps, params)


def agree(a: dict[str, float], b: dict[str, float], tol: float = AGREE_TOL) -> bool:
    return all(abs(wrap_angle(a[k] - b[k])) <= tol for k in a.keys() & b.keys())


def flips(a: dict[str, float], b: dict[str, float], tol: float = FLIP_TOL) -> bool:
    """Whether some common peer is turned by about 180° between a and b."""
    return any(abs(wrap_angle(a[k] - b[k] + math.pi)) <= tol for k in a.keys() & b.keys())


@dataclass
class MergeTracker:
    """Keeps the merge in use (``current``) across accepted and rejected hypotheses.

    Whatever would change it, its first rotations, a peer it does not have yet or a rotation
    contradicting it, must be accepted ``confirmations`` times in a row, agreeing with each
    other, before it is taken; an accepted refinement of it (the same peers, within 2°) is
    taken at once, and a rejection never unsets it. A change that turns a peer of the merge
    in use by 180° must also win by ``flip_switch`` symmetry-breaking votes: in a symmetric
    scene the flip is the likely mistake, and the merge in use won its own confirmations.
    """

    confirmations: int = 2
    flip_switch: int = 12
    current: dict[str, float] | None = None
    pending: dict[str, float] | None = None
    pending_wins: int = 0

    def update(
        self, accepted: bool, rotations: dict[str, float], flip_margin: float = 0.0
    ) -> dict[str, float] | None:
        cur = self.current or {}
        if not accepted or (flips(cur, rotations) and flip_margin < self.flip_switch):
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


class MergePlugin(Plugin):
    name = "merge"

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg: MergeConfig = robot.merge
        self.params = params_from(self.cfg)
        self.tracker = MergeTracker(self.cfg.confirmations, self.cfg.flip_switch)
        self._own: OccupancyGrid | None = None
        self._center: tuple[float, float] | None = None
        self._peers: dict[str, PeerState] = {}
        self._dirty = asyncio.Event()
        self._revision = 0
        self.cycles: collections.deque[int] = collections.deque(maxlen=64)
        """Input revision each cycle started from (for tests and the log)."""
        self.history: collections.deque[tuple[int, MergeResult]] = collections.deque(maxlen=16)
        """The last results published, with the input revision each was computed from."""
        self._saved: dict[str, float] | None = None
        """The merge in use as last saved (or restored)."""

    def _changed(self) -> None:
        self._revision += 1
        self._dirty.set()

    async def _watch_map(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(MAP, mode="latest", replay_latest=True) as sub:
            async for grid in sub:
                if grid is not self._own:
                    self._own = grid
                    self._changed()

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
                old = self._peers.get(st.name)
                if st.map is None or st.center is None:
                    continue
                if old is None or old.map is not st.map or old.center != st.center:
                    self._peers[st.name] = st
                    self._changed()

    def inputs(self) -> tuple[MapInput, list[MapInput]] | None:
        """Our map and the peers' maps, or None while something is missing."""
        if self._own is None or self._center is None or not self._peers:
            return None
        peers = [
            (name, st.map, st.center)
            for name, st in sorted(self._peers.items())
            if st.map is not None and st.center is not None
        ]
        return (self.robot.name, self._own, self._center), peers

    def result(self, out: MergeOutcome) -> MergeResult:
        """The message for one cycle; the lead of the common depart point is the first
        robot by name among those merged (§3.2.4)."""
        margin = out.scores.get("flip_margin", 0.0)
        current = self.tracker.update(out.accepted, out.rotations, margin)
        owner = min([self.robot.name, *current]) if current is not None else None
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
        owner = min([self.robot.name, *current])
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
            got = self.inputs()
            if got is None:
                continue
            own, peers = got
            self.cycles.append(self._revision)
            try:
                out = await ctx.in_process(compute_merge, own, peers, self.params)
            except ValueError as exc:  # an unusable map: a rejection, the merge in use stays
                ctx.log.warning("merge impossible", error=str(exc))
                out = MergeOutcome(False, {}, {}, "unusable map", str(exc), 0.0)
            res = self.result(out)
            ctx.log.info(
                "merge", accepted=out.accepted, order=out.order, reason=out.reason,
                ms=round(out.compute_ms, 1), current=res.current is not None,
            )  # fmt: skip
            self.history.append((self.cycles[-1], res))
            ctx.bus.publish(MERGE, res)
            self._save(ctx, res.current)

    async def run(self, ctx: PluginContext) -> None:
        if self._saved is None:  # once per daemon, not on a plugin restart
            self._restore(ctx)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._watch_map(ctx), name="merge-map")
            tg.create_task(self._watch_center(ctx), name="merge-center")
            tg.create_task(self._watch_peers(ctx), name="merge-peers")
            tg.create_task(self._compute(ctx), name="merge-compute")
