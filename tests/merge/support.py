"""The merge tests' shared helpers: a map as a peer sends it, and the worker's next merge."""

from __future__ import annotations

import asyncio

import numpy as np

from robotd.frames import Pose2D
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.plugin import MergePlugin
from robotd.messages import MergeResult, OccupancyGrid, PeerState


def grid_of(m: GridMap, version: int) -> OccupancyGrid:
    """A merge map as SLAM publishes it (int8: -1 unknown, 0 free, 100 occupied)."""
    data = np.full(m.codes.shape, -1, np.int8)
    data[m.codes == FREE] = 0
    data[m.codes == OCC] = 100
    return OccupancyGrid(0.0, m.resolution, Pose2D(m.origin[0], m.origin[1], 0.0), data, version)


def peer(name: str, m: GridMap, seq: int) -> PeerState:
    """A peer's state carrying map ``m`` (its version is ``seq``) and its centre."""
    return PeerState(name, 0.0, seq, m.center, None, None, grid_of(m, seq))


async def next_merge(sub: object, plugin: MergePlugin, revision: int) -> MergeResult:
    """Results until one computed from input revision >= revision."""
    async with asyncio.timeout(60):
        while True:
            res: MergeResult = await sub.get()  # type: ignore[attr-defined]
            if any(r is res and rev >= revision for rev, r in plugin.history):
                return res
