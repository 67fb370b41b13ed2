"""The peer tests' fixtures: the key, the ports, a fleet on either transport."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest

from robotd.config import RobotConfig
from robotd.plugins import PluginContext
from tests.net.support import GHOST, KEY, NAMES, Fleet, free_port


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.key"
    path.write_bytes(KEY + b"\n")
    path.chmod(0o600)
    return path


@pytest.fixture
def ports() -> dict[str, int]:
    return {name: free_port() for name in (*NAMES, GHOST)}


@pytest.fixture(params=["tcp", "zenoh"])
def transport(request: pytest.FixtureRequest) -> str:
    """The peer tests that do not speak TCP themselves run on both transports."""
    return str(request.param)


@pytest.fixture
async def fleet(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
    transport: str,
) -> AsyncIterator[Fleet]:
    f = Fleet(robot_config, make_ctx, ports, key_file, transport)
    for i, name in enumerate(NAMES):
        f.start(name, i)
    try:
        yield f
    finally:
        await f.stop()


@pytest.fixture
async def tcp_fleet(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
) -> AsyncIterator[Fleet]:
    """Three robots over TCP, for the tests that attack its sockets."""
    f = Fleet(robot_config, make_ctx, ports, key_file)
    for i, name in enumerate(NAMES):
        f.start(name, i)
    try:
        yield f
    finally:
        await f.stop()
