"""The control socket: a real unix socket, round trips, hostile input, and the CLI."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import socket
import stat
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.messages import (
    CENTER,
    MERGE,
    MISSION,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    MergeResult,
    MissionStatus,
    NavState,
    NavStatus,
)
from robotd.nav import ctl, ctl_server
from robotd.nav.ctl_server import ControlSocketPlugin
from robotd.plugins import PluginContext


@contextlib.asynccontextmanager
async def serving(
    robot: RobotConfig, ctx: PluginContext
) -> AsyncIterator[tuple[ControlSocketPlugin, Path]]:
    plugin = ControlSocketPlugin(robot)
    # Wait for the socket by trying it: the server accepts as soon as it is listening.
    task = asyncio.create_task(plugin.run(ctx), name="test.ctl")
    try:
        async with asyncio.timeout(5):
            while True:
                try:
                    _, w = await asyncio.open_unix_connection(str(plugin.path))
                except (FileNotFoundError, ConnectionRefusedError):
                    await asyncio.sleep(0.01)
                    continue
                w.close()
                break
        yield plugin, plugin.path
    finally:
        await cancel_and_wait(task)


class Client:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def send_raw(self, data: bytes) -> dict[str, Any] | None:
        self.writer.write(data)
        await self.writer.drain()
        async with asyncio.timeout(5):
            line = await self.reader.readline()
        return json.loads(line) if line else None

    async def request(self, req: dict[str, Any]) -> dict[str, Any]:
        reply = await self.send_raw(json.dumps(req).encode() + b"\n")
        assert reply is not None
        return reply


@contextlib.asynccontextmanager
async def client(path: Path) -> AsyncIterator[Client]:
    reader, writer = await asyncio.open_unix_connection(str(path))
    try:
        yield Client(reader, writer)
    finally:
        writer.close()


@pytest.fixture
def robot(robot_config: Callable[..., RobotConfig]) -> RobotConfig:
    return robot_config()


async def test_socket_is_owner_only_and_round_trips(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(robot, "ctl")
    centers = ctx.bus.subscribe(CENTER, "queue")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    stops = ctx.bus.subscribe(NAV_STOP, "queue")
    async with serving(robot, ctx) as (_, path), client(path) as c:
        assert path == robot.state_dir / "robotd.sock"
        assert ctl.ControlSocketPlugin is ControlSocketPlugin  # the plugin table's path
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert await c.request({"cmd": "center", "x": 1.25, "y": -0.5}) == {
            "ok": True,
            "center": [1.25, -0.5],
        }
        center = centers.get_nowait()
        assert center is not None
        assert (center.x, center.y) == (1.25, -0.5)
        reply = await c.request({"cmd": "goal", "d": 1.5, "theta_deg": 270, "direction": 1})
        assert reply["ok"]
        goal = goals.get_nowait()
        assert goal is not None
        assert goal.goal_id == reply["goal_id"]
        assert goal.goal_id >= ctl_server.CTL_GOAL_ID_BASE
        assert (goal.d, goal.direction) == (1.5, 1)
        assert goal.theta == pytest.approx(-math.pi / 2)  # wrapped
        ctx.bus.publish(
            NAV_STATUS, NavStatus(0.0, NavState.MOVING, 1.5, 0.1, goal.goal_id, "circle")
        )
        status = await c.request({"cmd": "status"})
        assert status["ok"]
        assert status["robot"] == robot.name
        assert status["nav"]["state"] == "moving"
        assert status["nav"]["theta_deg"] == pytest.approx(math.degrees(0.1))
        assert status["center"] == [1.25, -0.5]
        assert status["mission"] is None
        assert status["merge"] == {"hypotheses": 0, "last_accepted": None, "current": None}
        started = time.monotonic() - 100.0
        ctx.bus.publish(MISSION, MissionStatus(0.0, 8, 8, 1, True, "", started, started + 90.0))
        ctx.bus.publish(
            MERGE,
            MergeResult(0.0, True, {"nevers": 0.5}, {}, "similarity", "", 2.0, {"nevers": 0.5}),
        )
        status = await c.request({"cmd": "status"})
        assert status["mission"] == {
            "completed": True,
            "goals_reached": 8,
            "goals_total": 8,
            "detours": 1,
            "gave_up": "",
            "time_s": 90.0,
        }
        assert status["merge"]["current"] == {"nevers": pytest.approx(math.degrees(0.5))}
        assert await c.request({"cmd": "stop"}) == {"ok": True}
        assert stops.get_nowait() is not None


@pytest.mark.parametrize(
    ("line", "error"),
    [
        (b"hello\n", "not JSON"),
        (b"\xff\xfe\x00garbage\n", "not JSON"),
        (b"[1, 2]\n", "JSON object"),
        (b'{"cmd": 5}\n', "cmd"),
        (b'{"cmd": "reboot"}\n', "unknown cmd"),
        (b'{"cmd": "center", "x": 1}\n', "missing number 'y'"),
        (b'{"cmd": "center", "x": "1", "y": 2}\n', "'x' must be a number"),
        (b'{"cmd": "center", "x": true, "y": 2}\n', "'x' must be a number"),
        (b'{"cmd": "center", "x": NaN, "y": 2}\n', "finite"),
        (b'{"cmd": "center", "x": 1e300, "y": 2}\n', "beyond"),
        (b'{"cmd": "goal", "d": -1, "theta_deg": 2}\n', "'d'"),
        (b'{"cmd": "goal", "d": 1, "theta_deg": Infinity}\n', "finite"),
        (b'{"cmd": "goal", "d": 1, "theta_deg": 0, "direction": 2}\n', "direction"),
        (b'{"cmd": "goal", "d": 1, "theta_deg": 0, "speed": 9}\n', "speed"),
        (b"[" * 10_000 + b"]" * 10_000 + b"\n", "line over"),
        (b"x" * 100_000, "line over"),
        (b"[" * 2000 + b"\n", "not JSON"),
    ],
)
async def test_hostile_lines_get_an_error_reply_and_the_server_lives_on(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext], line: bytes, error: str
) -> None:
    ctx = make_ctx(robot, "ctl")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    centers = ctx.bus.subscribe(CENTER, "queue")
    async with serving(robot, ctx) as (_, path):
        async with client(path) as c:
            reply = await c.send_raw(line)
            assert reply is not None
            assert reply["ok"] is False
            assert error in reply["error"]
        async with client(path) as c:  # still serving
            assert (await c.request({"cmd": "status"}))["ok"]
    assert goals.get_nowait() is None
    assert centers.get_nowait() is None


async def test_deeply_nested_json_within_the_limit_is_refused_cleanly(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(robot, "ctl")
    async with serving(robot, ctx) as (_, path), client(path) as c:
        reply = await c.send_raw(b"[" * 2040 + b"]" * 2040 + b"\n")
        assert reply is not None
        assert reply["ok"] is False
        # The same connection keeps working after an in-limit bad line.
        assert (await c.request({"cmd": "status"}))["ok"]


async def test_stale_socket_is_replaced_and_a_foreign_file_is_not(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(robot, "ctl")
    path = ctl.socket_path(robot)
    path.parent.mkdir(parents=True, exist_ok=True)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # a dead daemon's socket file
    async with serving(robot, ctx) as (_, served), client(served) as c:
        assert (await c.request({"cmd": "status"}))["ok"]
    assert not path.exists()  # removed on the way out
    path.write_text("not a socket")
    with pytest.raises(RuntimeError, match="not a socket"):
        await ControlSocketPlugin(robot).run(ctx)
    assert path.read_text() == "not a socket"


async def test_cli_main_talks_to_the_daemon(
    robot: RobotConfig,
    make_ctx: Callable[..., PluginContext],
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("ROBOTD_CONFIG", raising=False)
    ctx = make_ctx(robot, "ctl")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    parser = argparse.ArgumentParser(prog="robotd ctl")
    ctl.configure_parser(parser)
    async with serving(robot, ctx) as (_, path):
        args = parser.parse_args(["--socket", str(path), "goal", "1.2", "45", "--direction", "-1"])
        assert await asyncio.to_thread(ctl.main, args) == 0
        goal = goals.get_nowait()
        assert goal is not None
        assert (goal.d, goal.direction) == (1.2, -1)
        assert goal.theta == pytest.approx(math.pi / 4)
        args = parser.parse_args(["--socket", str(path), "status"])
        assert await asyncio.to_thread(ctl.main, args) == 0
        out = capsys.readouterr().out
        assert "robot   lyon" in out
        assert "center  not set" in out
        args = parser.parse_args(["--socket", str(path), "goal", "-3", "0"])
        assert await asyncio.to_thread(ctl.main, args) == 1
        assert "error:" in capsys.readouterr().out
        # Through the config file: the socket is nav.control_socket under state_dir.
        cfg = tmp_path / "robot.yaml"
        cfg.write_text(f"name: lyon\nstate_dir: {robot.state_dir}\n")
        args = parser.parse_args(["--config", str(cfg), "center", "0.5", "0.25"])
        assert await asyncio.to_thread(ctl.main, args) == 0
    args = parser.parse_args(["--socket", str(path), "stop"])
    assert ctl.main(args) == ctl.EX_UNAVAILABLE
    assert "cannot reach" in capsys.readouterr().err
    args = parser.parse_args(["--config", str(tmp_path / "missing.yaml"), "stop"])
    assert ctl.main(args) == 78
    assert ctl.main(parser.parse_args(["status"])) == 78
