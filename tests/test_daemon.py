"""Supervision: restarts with backoff, critical failures stop the base, staged shutdown,
sd_notify readiness and watchdog, and the real CLI stopping cleanly on SIGTERM."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterator
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any, ClassVar

import pytest
import structlog
from pydantic import BaseModel, ConfigDict, Field

from robotd import plugins as plugins_module
from robotd.aio import cancel_and_wait
from robotd.config import ConfigError, RobotConfig
from robotd.daemon import EX_SOFTWARE, Daemon, Timings
from robotd.messages import BASE_CMD, VelocityCommand
from robotd.plugins import ENTRY_POINT_GROUP, Plugin, PluginContext
from robotd.systemd import Notifier

ROOT = Path(__file__).resolve().parents[1]
FAST = Timings(
    backoff_initial_s=0.01,
    backoff_max_s=0.05,
    healthy_after_s=10.0,
    stage_timeout_s=0.3,
    emergency_timeout_s=0.3,
)


class Flaky(Plugin):
    """Crashes twice, then runs until cancelled."""

    name = "flaky"
    runs = 0
    running: asyncio.Event

    async def run(self, ctx: PluginContext) -> None:
        type(self).runs += 1
        if type(self).runs <= 2:
            raise RuntimeError(f"boom {type(self).runs}")
        type(self).running.set()
        await asyncio.Event().wait()


class Crasher(Plugin):
    name = "crasher"

    async def run(self, ctx: PluginContext) -> None:
        await asyncio.sleep(0.01)
        raise ValueError("safety layer exploded")


class FakeBase(Plugin):
    """Records the velocity commands that reach the base, and emergency stops."""

    name = "base"
    shutdown_stage = 1
    commands: ClassVar[list[VelocityCommand]] = []
    emergency: ClassVar[list[str]] = []
    order: ClassVar[list[str]] = []

    async def run(self, ctx: PluginContext) -> None:
        try:
            async for cmd in ctx.bus.subscribe(BASE_CMD, name="base"):
                self.commands.append(cmd)
        finally:
            self.order.append("base")

    def emergency_stop(self) -> None:
        self.emergency.append("stop")


class Controller(Plugin):
    name = "controller"
    order: ClassVar[list[str]] = FakeBase.order

    async def run(self, ctx: PluginContext) -> None:
        try:
            await asyncio.Event().wait()
        finally:
            self.order.append("controller")


class Stubborn(Plugin):
    """Refuses to stop while ``stubborn``: swallows its cancellation, as a buggy plugin does."""

    name = "stubborn"
    stubborn = True

    async def run(self, ctx: PluginContext) -> None:
        while True:
            try:
                await asyncio.sleep(10)
            except asyncio.CancelledError:
                if not type(self).stubborn:
                    raise


class Device(Plugin):
    name = "lidar_driver"
    devices = ("lidar",)
    go: asyncio.Event

    async def run(self, ctx: PluginContext) -> None:
        ctx.device("lidar", False, "no /dev/rplidar")
        await type(self).go.wait()
        ctx.device("lidar", True)
        await asyncio.Event().wait()


@pytest.fixture(autouse=True)
def reset_plugins() -> Iterator[None]:
    Flaky.runs = 0
    Stubborn.stubborn = True
    Flaky.running = asyncio.Event()
    Device.go = asyncio.Event()
    FakeBase.commands.clear()
    FakeBase.emergency.clear()
    FakeBase.order.clear()
    return


def make_daemon(robot: RobotConfig, *plugins: type[Plugin], **kwargs: Any) -> Daemon:
    return Daemon(robot, {p.name: p for p in plugins}, timings=FAST, **kwargs)


async def test_crashed_plugin_is_logged_and_restarted(
    robot_config: Callable[..., RobotConfig],
) -> None:
    daemon = make_daemon(robot_config(critical=[]), Flaky)
    with structlog.testing.capture_logs() as logs:
        run = asyncio.create_task(daemon.run())
        await asyncio.wait_for(Flaky.running.wait(), 5)
        daemon.request_stop("test")
        assert await run == 0
    crashes = [e for e in logs if e["event"] == "plugin crashed"]
    assert [c["error"] for c in crashes] == ["RuntimeError: boom 1", "RuntimeError: boom 2"]
    assert all(c.get("exc_info") for c in crashes)
    assert daemon.supervised[0].restarts == 2
    assert [e["attempt"] for e in logs if e["event"] == "restarting plugin"] == [1, 2]


async def test_backoff_is_unhealthy(robot_config: Callable[..., RobotConfig]) -> None:
    slow = Timings(backoff_initial_s=5.0, backoff_max_s=5.0, stage_timeout_s=0.3)
    daemon = Daemon(robot_config(critical=[]), {"flaky": Flaky}, timings=slow)
    run = asyncio.create_task(daemon.run())
    for _ in range(100):
        if daemon.supervised[0].state == "backoff":
            break
        await asyncio.sleep(0.01)
    ok, why = daemon.healthy()
    assert not ok
    assert "flaky restarting" in why
    daemon.request_stop("test")
    assert await run == 0


async def test_critical_failure_stops_base_and_exits_nonzero(
    robot_config: Callable[..., RobotConfig],
) -> None:
    daemon = make_daemon(robot_config(critical=["crasher"]), Crasher, FakeBase)
    code = await asyncio.wait_for(daemon.run(), 5)
    assert code == EX_SOFTWARE
    assert "crasher" in daemon.stop_reason
    assert FakeBase.emergency == ["stop"]
    assert FakeBase.commands, "the base never saw a stop command"
    assert all(c.v == 0.0 and c.omega == 0.0 for c in FakeBase.commands)


async def test_shutdown_in_stages_names_stuck_tasks(
    robot_config: Callable[..., RobotConfig],
) -> None:
    daemon = make_daemon(robot_config(critical=[]), FakeBase, Controller, Stubborn)
    run = asyncio.create_task(daemon.run())
    try:
        await asyncio.sleep(0.05)
        with structlog.testing.capture_logs() as logs:
            daemon.request_stop("test")
            assert await run == 0
    finally:
        # Let the stubborn task go so the test leaves nothing behind.
        Stubborn.stubborn = False
        for sup in daemon.supervised:
            if sup.task is not None and not sup.task.done():
                await cancel_and_wait(sup.task)
    # Controllers stop before drivers, and the last thing the base hears is a stop.
    assert FakeBase.order == ["controller", "base"]
    assert FakeBase.commands[-1].v == 0.0
    assert daemon.not_stopped == ["stubborn"]
    stuck = [e for e in logs if e["event"] == "tasks did not stop in time"]
    assert stuck
    assert stuck[0]["tasks"] == ["stubborn"]


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.setblocking(False)
    yield sock
    sock.close()


async def recv_until(sock: socket.socket, wanted: str) -> list[str]:
    loop = asyncio.get_running_loop()
    got: list[str] = []
    async with asyncio.timeout(5):
        while not any(wanted in m for m in got):
            got.append((await loop.sock_recv(sock, 4096)).decode())
    return got


async def test_ready_once_devices_are_up_and_watchdog_while_healthy(
    robot_config: Callable[..., RobotConfig],
    notify_socket: socket.socket,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier(notify_socket.getsockname())
    daemon = make_daemon(robot_config(critical=[]), Device, notifier=notifier)
    run = asyncio.create_task(daemon.run())
    before = await recv_until(notify_socket, "STATUS=waiting for lidar")
    assert not any("READY=1" in m for m in before)
    Device.go.set()
    after = await recv_until(notify_socket, "READY=1")
    await recv_until(notify_socket, "WATCHDOG=1")
    daemon.request_stop("test")
    assert await run == 0
    assert any("no /dev/rplidar" in m for m in before + after)


def test_notifier_is_a_noop_outside_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = Notifier()
    assert not notifier.enabled
    assert notifier.notify("READY=1") is False


async def test_cli_daemon_starts_logs_pipeline_and_stops_on_sigterm(tmp_path: Path) -> None:
    config = tmp_path / "robot.yaml"
    config.write_text(
        f"name: lyon\nstate_dir: {tmp_path / 'state'}\npipeline: [center]\ncritical: []\n"
        "nav: {center: [1.0, 2.0]}\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("NOTIFY_SOCKET", None)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "robotd",
        "--config",
        str(config),
        "--log-format",
        "json",
        stderr=asyncio.subprocess.PIPE,
        env=env,
    )
    assert proc.stderr is not None
    lines: list[str] = []
    async with asyncio.timeout(30):
        while not any('"starting"' in line for line in lines):
            lines.append((await proc.stderr.readline()).decode())
        proc.send_signal(signal.SIGTERM)
        rest = (await proc.stderr.read()).decode()
        code = await proc.wait()
    assert code == 0
    start = next(line for line in lines if '"starting"' in line)
    assert start.startswith("<6>{")  # journald priority prefix on JSON lines
    assert '"pipeline": ["center"]' in start
    assert "signal SIGTERM" in rest
    assert '"stopped"' in rest


class ThirdParty(Plugin):
    """A plugin from another package, with its own config section (the report's future
    gesture-recognition layer would be one)."""

    name = "gestures"

    class Config(BaseModel):
        model_config = ConfigDict(extra="forbid")
        camera: str = "kinect"
        fps: int = Field(15, gt=0)

    config_model = Config

    async def run(self, ctx: PluginContext) -> None:
        await asyncio.Event().wait()


def test_third_party_plugins_come_from_entry_points(
    robot_config: Callable[..., RobotConfig], monkeypatch: pytest.MonkeyPatch
) -> None:
    ep = EntryPoint("gestures", f"{__name__}:ThirdParty", ENTRY_POINT_GROUP)
    monkeypatch.setattr(plugins_module, "entry_points", lambda group: [ep])
    robot = robot_config(pipeline=["gestures"], plugins={"gestures": {"fps": 30}})
    daemon = Daemon.from_config(robot)
    (sup,) = daemon.supervised
    assert isinstance(sup.plugin, ThirdParty)
    assert sup.plugin.config == ThirdParty.Config(fps=30)
    assert "gestures" in plugins_module.available_plugins()
    bad = robot_config(pipeline=["gestures"], plugins={"gestures": {"fps": 0, "x": 1}})
    with pytest.raises(ConfigError) as info:
        Daemon.from_config(bad)
    assert info.value.lines == [
        "plugins.gestures.fps: Input should be greater than 0",
        "plugins.gestures.x: Extra inputs are not permitted",
    ]
    with pytest.raises(ConfigError, match=r"pipeline\[0\]: no plugin named 'nothing'"):
        Daemon.from_config(robot_config(pipeline=["nothing"]))


async def test_a_silent_heartbeat_makes_the_daemon_unhealthy(tmp_path: Path) -> None:
    class Ticking(Plugin):
        name = "ticking"
        heartbeat_s = 0.5

        async def run(self, ctx: PluginContext) -> None:
            await asyncio.Event().wait()

    robot = RobotConfig(name="r", state_dir=tmp_path, pipeline=[], critical=[])
    daemon = Daemon(robot, {"ticking": Ticking})
    sup = daemon.supervised[0]
    sup.state = "running"
    t0 = sup.ctx.started
    assert daemon.healthy(t0 + 0.4) == (True, "running")
    ok, why = daemon.healthy(t0 + 0.6)
    assert not ok
    assert why.startswith("ticking: loop silent for 0.6 s")
    sup.ctx.beat()
    assert daemon.healthy(sup.ctx.last_beat + 0.4) == (True, "running")  # type: ignore[operator]
