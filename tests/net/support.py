"""The peer tests' fleet on loopback: three robots' plugins on buses of their own, the
world they publish, and what each should see of the others."""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robotd.aio import cancel_and_wait
from robotd.bus import Bus, Subscription
from robotd.config import RobotConfig
from robotd.frames import FrameTree, Pose2D
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    MERGE,
    PEER_STATE,
    Frames,
    MergeResult,
    OccupancyGrid,
    PeerState,
    SceneCenter,
)
from robotd.net.peers_plugin import PeersPlugin
from robotd.plugins import PluginContext

KEY = b"fleet key for the loopback tests, 40 bytes"
WAIT_S = 30.0
"""How long a test waits for what the fleet should do (a loaded machine is slow)."""
NAMES = ("lyon", "nevers", "auckland")
GHOST = "ghost"
"""A configured peer that never runs: hostile clients authenticate as it."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def world(i: int, version: int = 1) -> tuple[OccupancyGrid, SceneCenter, Frames, MergeResult]:
    """Robot ``i``'s own map, centre, frames and merge result (distinct per robot)."""
    rng = np.random.default_rng(i)
    data = np.full((120, 100), -1, dtype=np.int8)
    data[20:100, 20:80] = 0
    data[20, 20:80] = 100
    speckle = rng.random(data.shape) < 0.05
    data[speckle] = rng.integers(0, 101, int(speckle.sum()), dtype=np.int8)
    now = time.monotonic()
    grid = OccupancyGrid(now, 0.05, Pose2D(-2.5, -3.0, 0.1 * i), data, version)
    center = SceneCenter(now, 0.5 + 0.2 * i, -0.25 * i)  # inside the map, as it must be
    tree = (
        FrameTree()
        .with_edge("map", "center", Pose2D(center.x, center.y, 0.0))
        .with_edge("center", "depart", Pose2D(1.5, 0.0, math.pi))
        .with_edge("map", "base_link", Pose2D(1.0 + 0.2 * i, 1.0, 0.3 * i))
    )
    merge = MergeResult(now, i % 2 == 0, {"x": 0.1 * i}, {"x": 0.5}, "similarity", "a+b", 3.0)
    return grid, center, Frames(now, tree), merge


@dataclass
class Robot:
    name: str
    bus: Bus
    plugin: PeersPlugin
    task: asyncio.Task[None]
    states: Subscription[PeerState]

    def publish(self, i: int, version: int = 1) -> None:
        grid, center, frames, merge = world(i, version)
        self.bus.publish(MAP, grid)
        self.bus.publish(CENTER, center)
        self.bus.publish(FRAMES, frames)
        self.bus.publish(MERGE, merge)

    async def state_of(
        self, peer: str, pred: Callable[[PeerState], bool] = lambda s: True, wait_s: float = 30
    ) -> PeerState:
        """The next PeerState of ``peer`` that satisfies ``pred``."""
        async with asyncio.timeout(wait_s):
            async for state in self.states:
                if state.name == peer and pred(state):
                    return state
        raise AssertionError("subscription closed")

    async def stop(self) -> None:
        await cancel_and_wait(self.task)
        self.states.close()


class Fleet:
    def __init__(
        self,
        robot_config: Callable[..., RobotConfig],
        make_ctx: Callable[..., PluginContext],
        ports: dict[str, int],
        key_file: Path,
        transport: str = "tcp",
        **net: Any,
    ) -> None:
        self.robot_config, self.make_ctx, self.ports, self.key_file = (
            robot_config,
            make_ctx,
            ports,
            key_file,
        )
        self.transport = transport
        self.net = {
            "period_s": 0.1,
            "reconnect_min_s": 0.05,
            "reconnect_max_s": 0.4,
            "handshake_timeout_s": 0.5,
            "frame_timeout_s": 0.5,
            "silence_timeout_s": 1.0,
            "write_timeout_s": 1.0,
            "max_frame_bytes": 256 * 1024,
            **net,
        }
        self.robots: dict[str, Robot] = {}

    def config(self, name: str) -> RobotConfig:
        if self.transport == "zenoh":
            return self.robot_config(name=name, net=self.zenoh_net(name))
        peers = [
            {"name": other, "host": "127.0.0.1", "port": port}
            for other, port in self.ports.items()
            if other != name
        ]
        net = {
            "listen_host": "127.0.0.1",
            "listen_port": self.ports[name],
            "peers": peers,
            "key_file": str(self.key_file),
            **self.net,
        }
        return self.robot_config(name=name, net=net)

    def zenoh_net(self, name: str) -> dict[str, Any]:
        """Zenoh on loopback: each robot listens on its port and dials the others' (no
        multicast: the sandbox need not have it); the names allowed are the fleet's."""
        return {
            "transport": "zenoh",
            "zenoh": zenoh_endpoints(name, self.ports),
            "key_file": str(self.key_file),
            **self.net,
        }

    def start(self, name: str, i: int, log: Any = None) -> Robot:
        bus = Bus()
        plugin = PeersPlugin(self.config(name))
        ctx = self.make_ctx(plugin.robot, "peers", shared_bus=bus)
        if log is not None:
            ctx.log = log
        states = bus.subscribe(PEER_STATE, "queue", maxsize=256)
        robot = Robot(name, bus, plugin, asyncio.create_task(plugin.run(ctx), name=name), states)
        robot.publish(i)
        self.robots[name] = robot
        return robot

    async def stop(self) -> None:
        for robot in self.robots.values():
            await robot.stop()


def zenoh_endpoints(name: str, ports: dict[str, int]) -> dict[str, Any]:
    """``net.zenoh`` of ``name`` on loopback: it listens on its port and dials every other
    robot's but the ghost's (nobody listens there); every name in ``ports`` is allowed."""
    return {
        "mode": "peer",
        "allow": sorted(ports),
        "listen": [f"tcp/127.0.0.1:{ports[name]}"],
        "connect": [
            f"tcp/127.0.0.1:{port}" for other, port in ports.items() if other not in {name, GHOST}
        ],
        "scouting": False,
    }


def expected(i: int) -> tuple[tuple[float, float], Pose2D, Pose2D]:
    _, center, frames, _ = world(i)
    tree = frames.tree
    return (center.x, center.y), tree.lookup("center", "base_link"), tree.lookup("center", "depart")


# --- pure helpers ------------------------------------------------------------------------------


async def until(
    pred: Callable[[], bool], what: str, poke: Callable[[], None] = lambda: None
) -> None:
    """Wait for ``pred`` (polled; ``poke`` is called each time, e.g. to send again)."""
    try:
        async with asyncio.timeout(WAIT_S):
            while not pred():
                poke()
                await asyncio.sleep(0.05)
    except TimeoutError:
        raise AssertionError(f"never: {what}") from None
