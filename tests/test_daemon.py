"""Supervision: restarts with backoff, critical failures stop the base, staged shutdown,
sd_notify readiness and watchdog, and the real CLI stopping cleanly on SIGTERM."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any, ClassVar

import pytest
import structlog
from pydantic import BaseModel, ConfigDict, Field

from robotd import plugins as plugins_module
from robotd.aio import cancel_and_wait
from robotd.config import ConfigError, RobotConfig
from robotd.daemon import EX_SOFTWARE, Daemon, Health, Timings
from robotd.messages import BASE_CMD, VelocityCommand
from robotd.plugins import ENTRY_POINT_GROUP, Plugin, PluginContext
from robotd.sim.supervisor import group_members
from robotd.systemd import Notifier
from tests.support import ROOT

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


def make_daemon(robot: RobotConfig, *plugins: type[Plugin[Any]], **kwargs: Any) -> Daemon:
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


async def test_a_plugin_in_backoff_degrades_status_but_feeds_the_watchdog(
    robot_config: Callable[..., RobotConfig],
    notify_socket: socket.socket,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 14: a merge plugin in backoff made the daemon unhealthy, so systemd's watchdog
    would have killed a robot that could still drive safely."""
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    slow = Timings(backoff_initial_s=30.0, backoff_max_s=30.0, stage_timeout_s=0.3)
    notifier = Notifier(notify_socket.getsockname())
    daemon = Daemon(robot_config(critical=[]), {"flaky": Flaky}, timings=slow, notifier=notifier)
    run = asyncio.create_task(daemon.run())
    got = await recv_until(
        notify_socket, "STATUS=degraded: flaky restarting (RuntimeError: boom 1)"
    )
    after = await recv_until(notify_socket, "WATCHDOG=1")
    assert daemon.supervised[0].state == "backoff"
    assert daemon.health().motion_safe
    daemon.request_stop("test")
    assert await run == 0
    assert not any("unsafe" in m for m in got + after)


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


class Ticking(Plugin):
    """A loop the robot's motion depends on: beats while ``ticking`` is set."""

    name = "ticking"
    heartbeat_s = 0.3
    ticking: asyncio.Event

    async def run(self, ctx: PluginContext) -> None:
        while True:
            await type(self).ticking.wait()
            ctx.beat()
            await asyncio.sleep(0.02)


def test_heartbeats_are_due_from_the_first_beat_or_from_ready(tmp_path: Path) -> None:
    robot = RobotConfig(name="r", state_dir=tmp_path, pipeline=[], critical=[])
    daemon = Daemon(robot, {"ticking": Ticking})
    sup = daemon.supervised[0]
    sup.state = "running"
    t0 = sup.ctx.started
    # Waiting for devices (or compiling kernels) before the first beat is not frozen.
    assert daemon.health(t0 + 100.0) == Health(True, "starting")
    daemon.ready_at = t0 + 100.0
    assert daemon.health(t0 + 100.2) == Health(True, "running")
    assert daemon.health(t0 + 100.4) == Health(False, "unsafe: ticking: loop silent for over 0.3 s")
    sup.ctx.beat()
    beat = sup.ctx.last_beat
    assert beat is not None
    assert daemon.health(beat + 0.2).motion_safe
    # A heartbeat plugin in backoff is silent too: the robot's motion depends on it.
    sup.state, sup.last_error = "backoff", "RuntimeError: x"
    assert daemon.health(beat + 0.2) == Health(
        True, "degraded: ticking restarting (RuntimeError: x)"
    )
    assert daemon.health(beat + 0.5) == Health(
        False, "unsafe: ticking: loop silent for over 0.3 s; ticking restarting (RuntimeError: x)"
    )


async def test_watchdog_is_withheld_while_a_heartbeat_loop_is_silent(
    robot_config: Callable[..., RobotConfig],
    notify_socket: socket.socket,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    Ticking.ticking = asyncio.Event()
    Ticking.ticking.set()
    notifier = Notifier(notify_socket.getsockname())
    daemon = make_daemon(robot_config(critical=[]), Ticking, notifier=notifier)
    run = asyncio.create_task(daemon.run())
    await recv_until(notify_socket, "WATCHDOG=1")
    Ticking.ticking.clear()
    await recv_until(notify_socket, "STATUS=unsafe: ticking: loop silent")
    Ticking.ticking.set()
    frozen = await recv_until(notify_socket, "STATUS=running")
    await recv_until(notify_socket, "WATCHDOG=1")
    daemon.request_stop("test")
    assert await run == 0
    # Not one ping from the moment the loop fell silent until the one that says it is back.
    assert frozen[-1] == "WATCHDOG=1\nSTATUS=running"
    assert not any("WATCHDOG=1" in m for m in frozen[:-1])


POOL_DAEMON = r"""
import asyncio, sys
from robotd.config import parse_config
from robotd.daemon import Daemon
from robotd.log import configure_logging
from robotd.plugins import Plugin

JOB = "import os, time; os.write(1, b'worker %d\\n' % os.getpid()); time.sleep(600)"

class Busy(Plugin):
    name = "busy"

    async def run(self, ctx):
        await ctx.in_process(exec, JOB)  # the worker says it is busy on our stdout

configure_logging("info", "json")
robot = parse_config(
    {"name": "r", "state_dir": sys.argv[1], "pipeline": [], "critical": []}, environ={}
)
sys.exit(asyncio.run(Daemon(robot, {"busy": Busy}).run()))
"""


@contextlib.asynccontextmanager
async def pool_daemon(tmp_path: Path) -> AsyncIterator[tuple[asyncio.subprocess.Process, int]]:
    """A daemon whose process pool is busy with a ten-minute job: it and the worker's pid.
    Whatever the test does, nothing of its process group outlives the test."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("NOTIFY_SOCKET", None)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-c",
        POOL_DAEMON,
        str(tmp_path / "state"),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        async with asyncio.timeout(60):
            line = (await proc.stdout.readline()).decode()
        assert line.startswith("worker "), line
        yield proc, int(line.split()[1])
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        await proc.communicate()


async def process_exit(pid: int) -> None:
    """Wait until process ``pid`` (not necessarily our child) has exited."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    loop = asyncio.get_running_loop()
    gone = loop.create_future()
    loop.add_reader(fd, gone.set_result, None)
    try:
        await gone
    finally:
        loop.remove_reader(fd)
        os.close(fd)


async def test_pool_workers_die_with_a_killed_daemon(tmp_path: Path) -> None:
    """Issue 13: after kill -9 the forkserver and the pool worker (~160 MB) stayed for
    minutes; nothing of the daemon's process group may outlive it."""
    async with pool_daemon(tmp_path) as (proc, worker):
        proc.kill()
        await proc.wait()
        async with asyncio.timeout(30):
            await process_exit(worker)
            while True:  # the resource tracker too: nothing of the group is left
                if not group_members(proc.pid):
                    break
                await asyncio.sleep(0.05)


async def test_sigterm_stops_a_busy_pool_within_the_staged_shutdown(tmp_path: Path) -> None:
    """Issue 13: on SIGTERM the log said "executor did not stop in time"."""
    async with pool_daemon(tmp_path) as (proc, worker):
        assert proc.stderr is not None
        proc.send_signal(signal.SIGTERM)
        async with asyncio.timeout(30):
            log = (await proc.stderr.read()).decode()
            await proc.wait()
            await process_exit(worker)
    assert proc.returncode == 0, log
    assert "did not stop in time" not in log
    assert '"killing busy pool workers"' in log
    assert '"not_stopped": null' in log
