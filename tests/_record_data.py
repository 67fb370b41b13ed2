"""Synthetic bus traffic for the record tests: a robot driving a slow arc past walls."""

from __future__ import annotations

import asyncio
import math
from collections import Counter
from typing import Any

import numpy as np

from robotd import messages as m
from robotd.bus import Bus, Topic
from robotd.frames import FrameTree, Pose2D

SCAN_N = 360


def scan(i: int, rng: np.random.Generator) -> m.Scan:
    angles = np.sort(rng.uniform(0.0, 2 * math.pi, SCAN_N))  # RPLidar angles are uneven
    ranges = rng.uniform(0.1, 8.0, SCAN_N)
    valid = (ranges > 0.15) & (rng.random(SCAN_N) > 0.05)
    quality = rng.integers(0, 64, SCAN_N).astype(np.uint8)
    return m.Scan(0.18 * i, angles, ranges, valid, quality, 0.15, 12.0, 0.18)


def odom(k: int, stamp: float | None = None) -> m.Odometry:
    t = 0.045 * k
    return m.Odometry(
        t if stamp is None else stamp, Pose2D(0.1 * t, 0.02 * t * t, 0.05 * t), 0.1, 0.05
    )


def grid(stamp: float, version: int, rng: np.random.Generator) -> m.OccupancyGrid:
    data = rng.integers(-1, 101, (60, 80)).astype(np.int8)
    return m.OccupancyGrid(stamp, 0.05, Pose2D(-2.0, -1.5, 0.0), data, version)


async def drive(bus: Bus, scans: int = 60, seed: int = 0) -> Counter[str]:
    """Publish a run's worth of messages, yielding between them as separate device
    callbacks would; returns how many messages went out on each topic."""
    rng = np.random.default_rng(seed)
    sent: Counter[str] = Counter()

    def pub(topic: Topic[Any], msg: Any) -> None:
        bus.publish(topic, msg)
        sent[topic.name] += 1

    peer_maps: dict[int, m.OccupancyGrid] = {}
    pub(m.CENTER, m.SceneCenter(0.0, 1.0, 2.0))
    for i in range(scans):
        for k in range(4):
            pub(m.ODOM, odom(4 * i + k))
            await asyncio.sleep(0)
        s = scan(i, rng)
        pub(m.SCAN, s)
        await asyncio.sleep(0)
        pub(m.POSE, m.PoseStamped(s.stamp, Pose2D(0.01 * i, 0.0, 0.01 * i)))
        if i % 20 == 0:
            pub(m.MAP, grid(s.stamp, i // 20, rng))
        if i % 30 == 0:
            tree = FrameTree().with_edge("map", "center", Pose2D(1.0, 2.0, 0.0))
            pub(m.FRAMES, m.Frames(s.stamp, tree))
        if i % 15 == 0:
            version = 1 + i // 30  # 1, 1, 2, 2: a peer resends an unchanged map
            if version not in peer_maps:
                peer_maps[version] = grid(s.stamp, version, rng)
            peer_map = peer_maps[version]
            state = m.PeerState(
                "nevers", s.stamp, i, (0.5, 0.5), Pose2D(1.0, 0.0, 3.0), Pose2D(), peer_map
            )
            pub(m.PEER_STATE, state)
        if i % 25 == 0:
            rot, score = {"nevers": 0.1}, {"nevers": 0.8}
            pub(m.MERGE, m.MergeResult(s.stamp, i > 0, rot, score, "similarity", "a", 12.0))
        if i % 20 == 10:
            pub(m.NAV_STATUS, m.NavStatus(s.stamp, m.NavState.MOVING, 1.5, 0.1 * i, 1))
        if i == scans // 2:
            pub(m.SAFETY, m.SafetyEvent(s.stamp, "bumper", "left"))
        await asyncio.sleep(0)
    return sent
