"""Synthetic bus traffic for the record tests: a robot driving a slow arc past walls.

:func:`drive` publishes a run as fast as the loop allows; :class:`TrafficPlugin` publishes
one at the daemon's rates inside a real ``robotd`` process (loaded through an entry point,
as a third-party plugin is: :func:`traffic_daemon`), so that a test or a bench can kill that
process with SIGKILL in the middle of a recording.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from robotd import messages as m
from robotd.bus import Bus, Topic
from robotd.frames import FrameTree, Pose2D
from robotd.plugins import ENTRY_POINT_GROUP, Plugin, PluginContext
from robotd.section import Section
from robotd.slam.config import SlamConfig
from tests.support import ROOT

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


START_TIMEOUT_S = 120.0
ODOM_PER_SCAN = 9
"""Odometry at 50 Hz, scans at 5.5 Hz."""
ODOM_PERIOD_S = 0.02
MAP_EVERY = 11
"""A map (and a peer's state) every 11 scans, about every 2 s."""


def traffic_scan(i: int, stamp: float) -> m.Scan:
    """Scan ``i`` of a traffic run: its samples depend on ``i`` alone, so a test can
    rebuild every scan it expects back."""
    s = scan(i, np.random.default_rng(i))
    return m.Scan(stamp, s.angles, s.ranges, s.valid, s.quality, 0.15, 12.0, 0.18)


class TrafficPlugin(Plugin[Section]):
    """Publishes scans, odometry, poses, maps and peer states at the daemon's rates, stamped
    with ``time.monotonic()``, and prints ``scan I STAMP`` to stdout after each scan. It has
    no settings: its section (``plugins.traffic``) is the empty :class:`Section`."""

    name = "traffic"

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        loop = asyncio.get_running_loop()
        start = loop.time()
        k = 0
        while True:
            now = time.monotonic()
            bus.publish(m.ODOM, odom(k, now))
            if k % ODOM_PER_SCAN == 0:
                i = k // ODOM_PER_SCAN
                bus.publish(m.SCAN, traffic_scan(i, now))
                bus.publish(m.POSE, m.PoseStamped(now, Pose2D(0.01 * i, 0.0, 0.01 * i)))
                if i % MAP_EVERY == 0:
                    rng = np.random.default_rng(i)
                    bus.publish(m.MAP, grid(now, i, rng))
                    state = m.PeerState(
                        "nevers", now, i, (0.5, 0.5), Pose2D(), None, grid(now, i, rng)
                    )
                    bus.publish(m.PEER_STATE, state)
                print(f"scan {i} {now!r}", flush=True)
            k += 1
            await asyncio.sleep(max(0.0, start + k * ODOM_PERIOD_S - loop.time()))


def traffic_daemon(directory: Path, **record: Any) -> tuple[list[str], dict[str, str]]:
    """The command line and environment of a real ``robotd`` daemon whose pipeline is the
    traffic plugin and the recorder (files in ``directory/state/recordings``)."""
    site = directory / "site"
    dist = site / "robotd_traffic-0.dist-info"
    dist.mkdir(parents=True, exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: robotd-traffic\nVersion: 0\n")
    (dist / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\ntraffic = tests.record.support:TrafficPlugin\n"
    )
    config = {
        "name": "lyon",
        "state_dir": str(directory / "state"),
        "pipeline": ["traffic", "record"],
        "critical": [],
        "record": record,
    }
    path = directory / "robot.yaml"
    path.write_text(yaml.safe_dump(config))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    env.pop("NOTIFY_SOCKET", None)
    cmd = [sys.executable, "-m", "robotd", "--config", str(path), "--log-format", "json"]
    return cmd, env


@dataclass(frozen=True)
class Killed:
    state_dir: Path
    files: list[Path]
    published_scans: int
    killed_at: float


def kill_mid_recording(directory: Path, after_scans: int, **record: Any) -> Killed:
    """Run :func:`traffic_daemon`, SIGKILL it once it has published ``after_scans`` scans
    (and noted the time), and list the files it left."""
    cmd, env = traffic_daemon(directory, **record)
    with (directory / "daemon.log").open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, env=env, cwd=ROOT)
    assert proc.stdout is not None
    deadline = time.monotonic() + START_TIMEOUT_S
    published = 0
    try:
        while published < after_scans:
            line = proc.stdout.readline().decode()
            if not line:
                log_text = (directory / "daemon.log").read_text()[-2000:]
                raise RuntimeError(f"the daemon ended before it was killed: {log_text}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"fewer than {after_scans} scans in {START_TIMEOUT_S} s")
            if line.startswith("scan "):
                published = int(line.split()[1]) + 1
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    if proc.returncode != -signal.SIGKILL:
        raise RuntimeError(f"the daemon ended with {proc.returncode}, not by SIGKILL")
    files = sorted((directory / "state" / "recordings").glob("*.mcap"))
    return Killed(directory / "state", files, published, killed_at)


class SeededSlam(Plugin[SlamConfig]):
    """Stands in for SlamPlugin: pose = last odometry ∘ a seeded, scan-dependent nudge."""

    name = "slam"
    section = "slam"

    async def run(self, ctx: PluginContext) -> None:
        rng = np.random.default_rng(self.config.seed)
        scans = ctx.bus.subscribe(m.SCAN, "queue", maxsize=8)
        odoms = ctx.bus.subscribe(m.ODOM, "queue", maxsize=1000)
        last = Pose2D()
        count = 0
        async for s in scans:
            while (o := odoms.get_nowait()) is not None:
                last = o.pose
            noise = rng.normal(0.0, 0.01, 3)
            mean_range = float(np.mean(s.ranges[s.valid]))
            nudge = Pose2D(noise[0] + 1e-3 * mean_range, noise[1], noise[2])
            pose = await ctx.in_thread(last.compose, nudge)
            ctx.bus.publish(m.POSE, m.PoseStamped(s.stamp, pose))
            count += 1
            ctx.bus.publish(m.SLAM_STATUS, m.SlamStatus(s.stamp, pose, True, count, 0))
            if count % 10 == 0:
                ctx.bus.publish(m.MAP, grid(s.stamp, count, np.random.default_rng(count)))
