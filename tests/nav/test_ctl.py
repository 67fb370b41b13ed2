"""The control socket: a real unix socket, round trips, hostile input, and the CLI."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import socket
import stat
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robotd.aio import cancel_and_wait
from robotd.bus import Bus
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import (
    CENTER,
    MAP,
    MERGE,
    MERGE_REJECTED,
    MISSION,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    OPERATOR_LINKS,
    PEERS_REJECTED,
    MergeResult,
    MissionStatus,
    NavState,
    NavStatus,
    OccupancyGrid,
    OperatorLinks,
    Rejections,
)
from robotd.nav.ctl import cli as ctl
from robotd.nav.ctl import plugin as ctl_server
from robotd.nav.ctl.plugin import IDLE_TIMEOUT_S, MAX_CLIENTS, ControlSocketPlugin
from robotd.plugins import PluginContext
from tests.net.support import until
from tests.support import ROOT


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
        (b'{"cmd": "center", "x": 1e300, "y": 2}\n', "from the origin"),
        (b'{"cmd": "center", "x": 9999, "y": 0}\n', "from the origin"),  # issue 14
        (b'{"cmd": "center", "x": 12.5, "y": 0}\n', "outside the map"),
        (b'{"cmd": "center", "x": ' + b"1" * 400 + b', "y": 0}\n', "out of range"),  # issue 14
        (b'{"cmd": "goal", "d": ' + b"9" * 400 + b', "theta_deg": 0}\n', "out of range"),
        (
            b'{"cmd": "goal", "d": 1, "theta_deg": 0, "direction": ' + b"1" * 400 + b"}\n",
            "direction",
        ),
        (b'{"cmd": "goal", "d": 30, "theta_deg": 0}\n', "'d' must be in"),
        (b'{"cmd": "goal", "d": 1, "theta_deg": 0, "direction": 1.0}\n', "direction"),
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


async def test_clients_past_the_cap_are_refused_and_a_freed_slot_is_served(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    """MAX_CLIENTS clients idling on the socket hold their slots; one more is told "too
    many clients" and closed; once one of them leaves, a newcomer is served again."""
    ctx = make_ctx(robot, "ctl")
    async with serving(robot, ctx) as (plugin, path), contextlib.AsyncExitStack() as stack:
        holders = [await stack.enter_async_context(client(path)) for _ in range(MAX_CLIENTS)]
        for c in holders:  # each one has its slot (served, not only accepted)
            assert (await c.request({"cmd": "status"}))["ok"]
        async with client(path) as extra:
            assert await extra.request({"cmd": "status"}) == {
                "ok": False,
                "error": "too many clients",
            }
            assert await extra.reader.read() == b""
        holders[0].writer.close()
        await until(lambda: len(plugin._clients) < MAX_CLIENTS, "the first client's slot freed")
        async with client(path) as newcomer:
            assert (await newcomer.request({"cmd": "status"}))["ok"]


async def test_the_plugin_stops_at_once_with_a_client_connected(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    """A client idling on the socket does not hold the plugin (and the daemon's stop) for
    its idle timeout: since Python 3.12 a server's ``wait_closed`` waits for every
    connection to end, so the plugin ends them itself."""
    ctx = make_ctx(robot, "ctl")
    async with serving(robot, ctx) as (_, path):
        reader, writer = await asyncio.open_unix_connection(str(path))
        assert (await Client(reader, writer).request({"cmd": "status"}))["ok"]
        stop_asked = time.monotonic()
    stopped_in = time.monotonic() - stop_asked
    try:
        assert stopped_in < IDLE_TIMEOUT_S / 4, stopped_in
        assert await reader.read() == b""  # the client is told
    finally:
        writer.close()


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


async def test_the_centre_and_goals_are_checked_against_the_robots_own_map(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    """Issue 14: ``robotd ctl center 9999 0`` was accepted and the robot drove ≈1.4 m
    outwards. A centre must lie on the robot's map and its margin (before the first map:
    the area SLAM starts with), a goal's circle reach no farther."""
    ctx = make_ctx(robot, "ctl")
    centers = ctx.bus.subscribe(CENTER, "queue")
    async with serving(robot, ctx) as (_, path), client(path) as c:
        assert (await c.request({"cmd": "center", "x": 11.0, "y": -11.5}))["ok"]
        # SLAM's first map covers x 0..4, y 0..3 m: the margin is 2 m
        ctx.bus.publish(MAP, OccupancyGrid(0.0, 0.05, Pose2D(), np.zeros((60, 80), np.int8)))
        refused = await c.request({"cmd": "center", "x": 11.0, "y": -11.5})
        assert refused["ok"] is False
        assert "outside the map (x 0.00..4.00 m, y 0.00..3.00 m)" in refused["error"]
        assert (await c.request({"cmd": "center", "x": 5.5, "y": -1.5}))["ok"]
        far = await c.request({"cmd": "goal", "d": 10.5, "theta_deg": 0})  # reach: 9.92 m
        assert far["ok"] is False
        assert "the map and its margin end there" in far["error"]
        assert (await c.request({"cmd": "goal", "d": 5.0, "theta_deg": 0}))["ok"]
    got = [centers.get_nowait() for _ in range(3)]
    assert [(g.x, g.y) for g in got if g is not None] == [(11.0, -11.5), (5.5, -1.5)]


async def test_status_shows_what_was_refused_and_the_stations_attached(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext], capsys: pytest.CaptureFixture[str]
) -> None:
    ctx = make_ctx(robot, "ctl")
    ctx.bus.publish(PEERS_REJECTED, Rejections(0.0, {"unauthenticated": {"pending_full": 1200}}))
    ctx.bus.publish(MERGE_REJECTED, Rejections(0.0, {"auckland": {"center_outside_map": 3}}))
    ctx.bus.publish(OPERATOR_LINKS, OperatorLinks(0.0, ("op",), {"StopCommand": 2}, 1.25))
    async with serving(robot, ctx) as (_, path):
        async with client(path) as c:
            status = await c.request({"cmd": "status"})
        assert status["rejected"] == {
            "peers": {"unauthenticated": {"pending_full": 1200}},
            "merge": {"auckland": {"center_outside_map": 3}},
        }
        parser = argparse.ArgumentParser(prog="robotd ctl")
        ctl.configure_parser(parser)
        args = parser.parse_args(["--socket", str(path), "status"])
        assert await asyncio.to_thread(ctl.main, args) == 0
    out = capsys.readouterr().out
    assert "refused peers: 1200 pending_full from unauthenticated" in out
    assert "refused merge: 3 center_outside_map from auckland" in out
    assert "station op; 2 commands taken, 1.25 s CPU sending" in out


async def test_the_cli_refuses_a_centre_10_km_away(
    robot: RobotConfig, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(robot, "ctl")
    centers = ctx.bus.subscribe(CENTER, "queue")
    async with serving(robot, ctx) as (_, path):
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "robotd", "ctl", "--socket", str(path), "center", "9999", "0",
            stdout=asyncio.subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip
        out, _ = await proc.communicate()
    assert proc.returncode == 1
    assert out.decode().strip() == (
        "error: the centre (9999, 0) is more than 100 m from the origin"
    )
    assert centers.get_nowait() is None


# --- properties ------------------------------------------------------------------------------

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(10**300, 10**400)
    | st.floats()
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=5)
    ),
    max_leaves=20,
)
requests = st.fixed_dictionaries(
    {"cmd": st.sampled_from(["status", "center", "goal", "stop", "reboot"]) | json_values},
    optional={
        "x": json_values | st.floats(-200, 200),
        "y": json_values | st.floats(-200, 200),
        "d": json_values | st.floats(-5, 60),
        "theta_deg": json_values | st.floats(-720, 720),
        "speed": json_values | st.floats(-1, 2),
        "direction": json_values | st.integers(-2, 2),
    },
)


class Recorder:
    """A plugin logger keeping (level, event)."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, level: str) -> Callable[..., None]:
        return lambda event, **_: self.lines.append((level, event))


@settings(  # each example builds its own bus and plugin: the fixtures are only factories
    max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(req=requests, framing=st.sampled_from(["json", "bytes"]), junk=st.binary(max_size=40))
def test_any_request_gets_a_reply_and_only_possible_numbers_get_through(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    req: dict[str, Any],
    framing: str,
    junk: bytes,
) -> None:
    """Fuzzing the request handler: every line gets an ``ok`` reply or a clear error, no
    exception and no error in the log; what it publishes is physically possible."""
    robot = robot_config()
    ctx = make_ctx(robot, "ctl", shared_bus=Bus())
    log = Recorder()
    ctx.log = log
    centers = ctx.bus.subscribe(CENTER, "queue")
    goals = ctx.bus.subscribe(NAV_GOAL, "queue")
    plugin = ControlSocketPlugin(robot)
    line = json.dumps(req).encode() if framing == "json" else junk + json.dumps(req).encode()
    reply = plugin.serve(ctx, line)
    assert isinstance(reply["ok"], bool)
    assert reply["ok"] or not reply["error"].startswith("internal error"), reply
    json.dumps(reply, allow_nan=False)  # the reply itself is valid JSON
    assert not [entry for entry in log.lines if entry[0] in ("error", "exception")]
    if (center := centers.get_nowait()) is not None:
        assert reply["ok"]
        assert abs(center.x) <= 10.0 + robot.limits.center_margin_m
        assert abs(center.y) <= 10.0 + robot.limits.center_margin_m
    if (goal := goals.get_nowait()) is not None:
        assert robot.nav.guards.robot_radius < goal.d <= robot.limits.max_goal_d_m
        assert math.isfinite(goal.theta)
        assert goal.speed is None or 0.0 < goal.speed <= robot.devices.base.max_v
        assert goal.direction in (-1, 0, 1)
