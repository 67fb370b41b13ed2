"""Shared merges (issue 18): a peer's merge verified on our maps and adopted, one searcher
per merged group, and one depart point for the whole fleet; the worker on a real bus and
process pool, then three robots' peers, merge and centre plugins over loopback TCP."""

from __future__ import annotations

import asyncio
import itertools
import math
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.bus import Bus
from robotd.center.core import ADOPT_TOL, depart_owner
from robotd.center.plugin import CenterPlugin
from robotd.config import RobotConfig
from robotd.frames import CENTER as CENTER_FRAME
from robotd.frames import DEPART, FrameError, Pose2D, wrap_angle
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.params import MergeParams
from robotd.merge.plugin import MergePlugin
from robotd.merge.synthetic import robot_map, room
from robotd.merge.verify import merge
from robotd.merge.worker import Shared, in_our_frame, leader, news
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    MERGE,
    PEER_STATE,
    POSE,
    MergeResult,
    OccupancyGrid,
    PeerState,
    PoseStamped,
    SceneCenter,
)
from robotd.net.peers_plugin import PeersPlugin
from robotd.plugins import Plugin, PluginContext

NAMES = ("auckland", "lyon", "nevers")
"""Sorted: auckland leads the fleet (first by name)."""
STARTS = {"auckland": (240.0, 40.0), "lyon": (0.0, 10.0), "nevers": (120.0, -75.0)}
"""Where each robot's arc is (degrees about the centre) and how its map frame is turned."""
KEY = b"fleet key for the shared merge tests, 40 b"


def grid_of(m: GridMap, version: int) -> OccupancyGrid:
    data = np.full(m.codes.shape, -1, np.int8)
    data[m.codes == FREE] = 0
    data[m.codes == OCC] = 100
    return OccupancyGrid(0.0, m.resolution, Pose2D(m.origin[0], m.origin[1], 0.0), data, version)


@pytest.fixture(scope="module")
def maps() -> dict[str, GridMap]:
    """The report's room seen by three robots (built outside the event loop)."""
    w = room(True)
    return {n: robot_map(w, s, 30.0, 2.0, f, n) for n, (s, f) in STARTS.items()}


@pytest.fixture(scope="module")
def auckland_merge(maps: dict[str, GridMap]) -> dict[str, float]:
    """auckland's merge of the three maps: rotations of lyon and nevers into its frame."""
    out = merge([maps["auckland"], maps["lyon"], maps["nevers"]], MergeParams())
    assert out.accepted, out.reason
    return dict(out.rotations)


def test_a_peers_merge_in_our_frame() -> None:
    theirs = {"lyon": 0.5, "nevers": -1.0}  # auckland's: p_a = R(θ) p_k
    ours = in_our_frame("lyon", "auckland", theirs)
    assert ours is not None
    assert math.isclose(ours["auckland"], -0.5)
    assert math.isclose(ours["nevers"], -1.5)
    # composing back gives auckland's own rotation of nevers
    assert math.isclose(wrap_angle(ours["nevers"] - ours["auckland"]), -1.0)
    assert in_our_frame("quimper", "auckland", theirs) is None


def test_news_and_the_leader() -> None:
    cur = {"auckland": 0.5, "nevers": 1.0}
    first = Shared("auckland", {"auckland": 0.5})
    assert news("lyon", None, first)
    assert not news("lyon", cur, first)  # nothing we do not have
    assert news("lyon", {"auckland": 0.5}, Shared("nevers", cur))  # one more robot
    assert not news("lyon", cur, Shared("nevers", {"auckland": 0.5 + math.pi, "nevers": 1.0}))
    refined = {"auckland": 0.51, "nevers": 1.0}
    assert news("lyon", cur, Shared("auckland", refined))  # refined by the one we follow
    assert not news("lyon", cur, Shared("nevers", refined))  # ...not by one following us
    usable = {"auckland", "nevers"}
    assert leader("lyon", cur, usable, [Shared("auckland", refined)]) == Shared("auckland", refined)
    assert leader("lyon", cur, usable, [Shared("nevers", refined)]) is None  # nevers follows us
    assert leader("lyon", cur, usable, [Shared("auckland", {"auckland": 0.5})]) is None  # partial
    assert leader("auckland", cur, usable, [Shared("lyon", refined)]) is None  # we lead


def test_one_depart_owner_for_one_merged_set() -> None:
    assert depart_owner("nevers", {"lyon": 0.1, "auckland": 0.2}) == "auckland"
    assert depart_owner("auckland", {"nevers": 0.3, "lyon": 1.0}) == "auckland"
    assert depart_owner("lyon", {}) == "lyon"


def peer_state(name: str, m: GridMap, seq: int, current: dict[str, float] | None) -> PeerState:
    res = None
    if current is not None:
        res = MergeResult(0.0, True, current, {}, "similarity", "x", 1.0, current, None)
    return PeerState(name, 0.0, seq, m.center, None, None, grid_of(m, seq), merge=res)


async def first_result(sub: Any) -> MergeResult:
    async with asyncio.timeout(60):
        res: MergeResult = await sub.get()
    return res


async def run_lyon(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    maps: dict[str, GridMap],
    auckland_current: dict[str, float],
    **sections: Any,
) -> tuple[MergePlugin, MergeResult]:
    """lyon's worker hearing auckland (with its merge in use) and nevers; its first result."""
    robot = robot_config(**sections)
    ctx = make_ctx(robot, "merge")
    plugin = MergePlugin(robot)
    results = ctx.bus.subscribe(MERGE, mode="queue")
    task = asyncio.create_task(plugin.run(ctx), name="merge-under-test")
    try:
        for _ in range(5):  # the plugin subscribes (a replay gives the last peer only)
            await asyncio.sleep(0)
        ctx.bus.publish(PEER_STATE, peer_state("nevers", maps["nevers"], 1, None))
        ctx.bus.publish(PEER_STATE, peer_state("auckland", maps["auckland"], 1, auckland_current))
        for _ in range(5):  # the peers are taken before our own map completes the inputs
            await asyncio.sleep(0)
        ctx.bus.publish(CENTER, SceneCenter(0.0, *maps["lyon"].center))
        ctx.bus.publish(MAP, grid_of(maps["lyon"], 1))
        return plugin, await first_result(results)
    finally:
        await cancel_and_wait(task)
        results.close()


async def test_a_peers_merge_is_verified_and_adopted_without_a_search(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    maps: dict[str, GridMap],
    auckland_merge: dict[str, float],
) -> None:
    plugin, res = await run_lyon(robot_config, make_ctx, maps, auckland_merge)
    assert res.order == "shared:auckland"
    assert res.accepted, res.scores
    expected = in_our_frame("lyon", "auckland", auckland_merge)
    assert res.current == expected  # taken at once: it passed on our maps
    assert res.depart_owner == "auckland"
    assert (plugin.searched, plugin.verified) == (0, 1)


async def test_a_wrong_shared_merge_is_refused_and_we_search(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    maps: dict[str, GridMap],
    auckland_merge: dict[str, float],
) -> None:
    turned = {**auckland_merge, "lyon": auckland_merge["lyon"] + math.pi}  # a 180° error
    plugin, res = await run_lyon(robot_config, make_ctx, maps, turned)
    assert (plugin.searched, plugin.verified) == (1, 1)
    assert res.order != "shared:auckland"
    assert res.current is None  # our own search needs its confirmations
    assert plugin.tracker.current is None


async def test_without_sharing_every_robot_searches_alone(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    maps: dict[str, GridMap],
    auckland_merge: dict[str, float],
) -> None:
    plugin, res = await run_lyon(
        robot_config, make_ctx, maps, auckland_merge, merge={"share": False}
    )
    assert (plugin.searched, plugin.verified) == (1, 0)
    assert res.order != "shared:auckland"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Member:
    """One robot: peers, merge and centre plugins on its own bus (no SLAM, no drivers)."""

    def __init__(self, robot: RobotConfig, make_ctx: Callable[..., PluginContext]) -> None:
        self.robot, self.bus = robot, Bus()
        self.merge = MergePlugin(robot)
        plugins: list[Plugin[Any]] = [PeersPlugin(robot), self.merge, CenterPlugin(robot)]
        self.tasks = [
            asyncio.create_task(p.run(make_ctx(robot, p.name, shared_bus=self.bus)))
            for p in plugins
        ]

    def publish(self, m: GridMap, version: int) -> None:
        """Our centre, pose and map (a new version: SLAM updates it, cycles follow)."""
        self.bus.publish(CENTER, SceneCenter(0.0, *m.center))
        self.bus.publish(MAP, grid_of(m, version))
        pose = Pose2D(m.center[0] + 2.0, m.center[1], math.pi / 2)  # on its circle
        self.bus.publish(POSE, PoseStamped(0.0, pose))

    def depart(self) -> Pose2D | None:
        frames = self.bus.latest(FRAMES)
        if frames is None or CENTER_FRAME not in frames.tree:
            return None
        try:
            return frames.tree.lookup(CENTER_FRAME, DEPART)
        except FrameError:
            return None

    async def stop(self) -> None:
        for task in self.tasks:
            await cancel_and_wait(task)


def in_use(m: Member) -> dict[str, float] | None:
    res = m.bus.latest(MERGE)
    return None if res is None else res.current


async def test_three_robots_agree_on_one_merge_and_one_depart_point(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    maps: dict[str, GridMap],
    tmp_path: Path,
) -> None:
    key = tmp_path / "fleet.key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    ports = {n: free_port() for n in NAMES}
    net = {"listen_host": "127.0.0.1", "period_s": 0.2, "key_file": str(key)}
    fleet: dict[str, Member] = {}
    for name in NAMES:
        peers = [{"name": o, "host": "127.0.0.1", "port": ports[o]} for o in NAMES if o != name]
        robot = robot_config(
            name=name,
            state_dir=str(tmp_path / name),
            net={**net, "listen_port": ports[name], "peers": peers},
        )
        fleet[name] = Member(robot, make_ctx)
    lead = fleet["auckland"]
    try:
        async with asyncio.timeout(120):
            for version in itertools.count(1):
                for name, member in fleet.items():
                    member.publish(maps[name], version)
                await asyncio.sleep(0.5)
                merged = [in_use(m) for m in fleet.values()]
                if all(c is not None and len(c) == 2 for c in merged) and all(
                    m.merge.history and m.merge.history[-1][1].order == "shared:auckland"
                    for n, m in fleet.items()
                    if n != "auckland"
                ):
                    break
        ref = in_use(lead)
        assert ref is not None
        for name in ("lyon", "nevers"):
            theirs = in_use(fleet[name])
            assert theirs is not None
            assert theirs == in_our_frame(name, "auckland", ref)  # the very same merge
            assert fleet[name].bus.latest(MERGE).depart_owner == "auckland"  # type: ignore[union-attr]
        # one depart point: every robot's, brought into auckland's centre frame, is its own
        # (each holds the rotation it adopted it with while refinements stay within ADOPT_TOL)
        own = lead.depart()
        assert own is not None
        for name in ("lyon", "nevers"):
            d = fleet[name].depart()
            assert d is not None
            seen = Pose2D(0.0, 0.0, ref[name]) @ d
            off = math.hypot(seen.x - own.x, seen.y - own.y)
            assert off <= math.hypot(own.x, own.y) * ADOPT_TOL + 1e-6
            assert abs(wrap_angle(seen.theta - own.theta)) <= ADOPT_TOL + 1e-9
    finally:
        for m in fleet.values():
            await m.stop()
