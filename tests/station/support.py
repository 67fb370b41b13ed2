"""A robot's operator plugin on a bus of its own and a station config for it (loopback)."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np

from robotd.aio import cancel_and_wait
from robotd.bus import Bus
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import OccupancyGrid
from robotd.net.operator_plugin import OperatorPlugin
from robotd.plugins import PluginContext
from robotd.station.config import StationConfig, parse_station_config
from robotd.station.link import RobotLink

KEY = b"operator key for the loopback tests"
OTHER = b"a key no robot of this test knows!"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def grid(version: int = 1) -> OccupancyGrid:
    data = np.full((80, 60), -1, np.int8)
    data[10:70, 10:50] = 0
    data[10, 10:50] = 100
    return OccupancyGrid(time.monotonic(), 0.05, Pose2D(-1.5, -2.0, 0.0), data, version)


class Robot:
    def __init__(self, bus: Bus, plugin: OperatorPlugin, task: asyncio.Task[None]) -> None:
        self.bus, self.plugin, self.task = bus, plugin, task
        self.seen: dict[str, int] = {}

    async def rejection(self, reason: str) -> None:
        """Wait for one more rejection of ``reason`` than the last call saw."""
        want = self.seen.get(reason, 0) + 1
        async with asyncio.timeout(10):
            while self.plugin.rejected[reason] < want:  # noqa: ASYNC110 - a counter
                await asyncio.sleep(0.01)
        self.seen[reason] = want


@contextlib.asynccontextmanager
async def operator_robot(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> AsyncIterator[Robot]:
    key = tmp_path / "op.key"
    key.write_bytes(KEY + b"\n")
    key.chmod(0o600)  # a key others may read is refused (issue 14)
    cfg = robot_config(
        net={
            "operators": [{"name": "op", "key_file": str(key)}],
            "operator": {"listen_host": "127.0.0.1", "listen_port": free_port(),
                         "status_period_s": 0.05, "scan_period_s": 0.05},
        }
    )  # fmt: skip
    ctx = make_ctx(cfg, "operator")
    plugin = OperatorPlugin(cfg)
    task = asyncio.create_task(plugin.run(ctx), name="test.operator")
    try:
        async with asyncio.timeout(10):
            await plugin.listening.wait()
        yield Robot(ctx.bus, plugin, task)
    finally:
        await cancel_and_wait(task)


def station_config(tmp_path: Path, port: int, key: bytes = KEY) -> StationConfig:
    (tmp_path / "station.key").write_bytes(key)
    (tmp_path / "station.key").chmod(0o600)
    return parse_station_config(
        {
            "name": "op",
            "key_file": "station.key",
            "robots": [{"name": "lyon", "host": "127.0.0.1", "port": port}],
            "reconnect_min_s": 0.05,
            "reconnect_max_s": 0.2,
        },
        "<test>",
        tmp_path,
    )


class Received(list[Any]):
    """What a link handed over, with an event that fires on each arrival."""

    def __init__(self) -> None:
        super().__init__()
        self.changed = asyncio.Event()

    def add(self, robot: str, body: Any, received: float) -> None:
        self.append(body)
        self.changed.set()

    async def first(self, cls: type[Any]) -> Any:
        async with asyncio.timeout(10.0):
            while not (found := [b for b in self if isinstance(b, cls)]):
                self.changed.clear()
                await self.changed.wait()
        return found[0]


async def open_link(tmp_path: Path, robot: Robot, key: bytes = KEY, **kw: Any) -> Any:
    assert robot.plugin.port is not None
    cfg = station_config(tmp_path, robot.plugin.port, key)
    received = Received()
    link = RobotLink(cfg, cfg.robots[0], key, on_message=received.add, **kw)
    task = asyncio.create_task(link.run(), name="test.link")
    return link, task, received
