"""The simulator's systemd: the unit file's directives, and real daemons (the real CLI in a
subprocess) killed, frozen, broken and stopped under :class:`DaemonUnit`."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.sim.supervisor import (
    UNIT_FILE,
    DaemonUnit,
    EventLog,
    UnitSettings,
    parse_timespan,
    read_events,
    read_unit,
)
from tests.support import ROOT

FAST = dataclasses.replace(
    UnitSettings.shipped(), watchdog_s=1.0, restart_s=0.1, abort_timeout_s=2.0, stop_timeout_s=10.0
)


def test_the_unit_stops_the_base_after_every_death_and_watches_a_short_watchdog() -> None:
    service = read_unit(UNIT_FILE.read_text())["Service"]
    settings = UnitSettings.shipped()
    assert settings.watchdog_s is not None
    assert 0 < settings.watchdog_s <= 2.0
    assert service["Type"] == ["notify"]
    assert service["NotifyAccess"] == ["main"]
    assert service["Restart"] == ["on-failure"]
    assert 78 in settings.restart_prevent
    assert service["KillMode"] == ["control-group"]
    # ExecStopPost= stops the base of the very config ExecStart= runs.
    (start,) = service["ExecStart"]
    executable, *start_args = start.split()
    config = start_args[start_args.index("--config") + 1]
    (stop_post,) = service["ExecStopPost"]
    assert stop_post.lstrip("-").split() == [executable, "base", "stop", "--config", config]
    assert settings.stop_post == ("base", "stop", "--config", config)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_accepts_the_unit(tmp_path: Path) -> None:
    """``systemd-analyze verify`` wants the executables to exist: ours is this venv's."""
    robotd = Path(sys.executable).with_name("robotd")
    unit = tmp_path / "robotd.service"
    unit.write_text(UNIT_FILE.read_text().replace("/usr/local/bin/robotd", str(robotd)))
    result = subprocess.run(
        ["systemd-analyze", "verify", str(unit)],
        capture_output=True,
        text=True,
        check=False,
    )
    # Only complaints about this unit count (verify also reads the machine's other units).
    ours = [line for line in result.stderr.splitlines() if "robotd.service" in line]
    assert result.returncode == 0, result.stderr
    assert ours == []


def test_time_spans_and_unit_syntax() -> None:
    assert parse_timespan("2") == 2.0
    assert parse_timespan("500ms") == 0.5
    assert parse_timespan("1min 30s") == 90.0
    assert parse_timespan("infinity") is None
    with pytest.raises(ValueError, match="not a time span"):
        parse_timespan("soon")
    unit = read_unit("[Service]\n# a comment\nEnvironment=A=1\nEnvironment=B=2\\\n  C=3\n")
    assert unit == {"Service": {"Environment": ["A=1", "B=2 C=3"]}}
    with pytest.raises(ValueError, match="not a unit file line"):
        read_unit("[Service]\nnonsense\n")


def light_config(path: Path, state: Path, broken: bool = False) -> Path:
    """A real robot config with only the centre plugin: no devices, READY at once."""
    extra = "nav: {center: [.nan, 1.0]}\nbogus: 1\n" if broken else "nav: {center: [1.0, 2.0]}\n"
    path.write_text(f"name: lyon\nstate_dir: {state}\npipeline: [center]\ncritical: []\n{extra}")
    return path


@pytest.fixture
def event_log(tmp_path: Path) -> Iterator[EventLog]:
    log = EventLog(tmp_path / "events.jsonl")
    yield log
    log.close()


def make_unit(
    tmp_path: Path, log: EventLog, broken: bool = False, settings: UnitSettings = FAST
) -> DaemonUnit:
    config = light_config(tmp_path / "robot.yaml", tmp_path / "state", broken)
    marker = tmp_path / "stopped"
    # ExecStopPost= stands in for `robotd base stop` here: it leaves a mark per run.
    stop_post = [sys.executable, "-c", f"open({str(marker)!r}, 'a').write('stop\\n')"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return DaemonUnit(
        "lyon",
        [sys.executable, "-m", "robotd", "--config", str(config)],
        stop_post,
        directory=tmp_path,
        settings=settings,
        events=log,
        env=env,
    )


async def ready_pid(unit: DaemonUnit, count: int) -> int:
    """Wait until the unit's ``count``-th READY=1; the pid that sent it."""
    async with asyncio.timeout(60):
        await unit.changes.wait_until(lambda: unit.ready_count >= count and unit.ready.is_set())
    pid = unit.pid
    assert pid is not None
    return pid


def events(tmp_path: Path) -> list[dict[str, Any]]:
    return read_events(tmp_path / "events.jsonl")


async def stop_unit(unit: DaemonUnit, run: asyncio.Task[None]) -> None:
    await unit.stop()
    async with asyncio.timeout(30):
        await run


async def test_a_killed_daemon_gets_its_base_stopped_and_is_restarted(
    tmp_path: Path, event_log: EventLog
) -> None:
    unit = make_unit(tmp_path, event_log)
    run = asyncio.create_task(unit.run())
    try:
        first = await ready_pid(unit, 1)
        os.kill(first, signal.SIGKILL)
        second = await ready_pid(unit, 2)
    finally:
        await stop_unit(unit, run)
    assert second != first
    kinds = [(e["event"], e.get("how")) for e in events(tmp_path)]
    assert kinds[:5] == [
        ("started", None),
        ("ready", None),
        ("died", "killed by SIGKILL"),
        ("base_stop", None),
        ("started", None),
    ]
    assert kinds[-2:] == [("died", "exit status 0"), ("base_stop", None)]
    assert (tmp_path / "stopped").read_text() == "stop\nstop\n"
    assert unit.failed == ""
    assert unit.exit_code == 0


async def test_a_frozen_daemon_is_aborted_by_the_watchdog(
    tmp_path: Path, event_log: EventLog
) -> None:
    """SIGSTOP: the process is alive but sends nothing; pings from another process (as a
    pool worker might send) do not count (NotifyAccess=main)."""
    unit = make_unit(tmp_path, event_log)
    run = asyncio.create_task(unit.run())
    stranger = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        first = await ready_pid(unit, 1)
        os.kill(first, signal.SIGSTOP)
        pinging = asyncio.create_task(ping_forever(stranger, unit.notify_path))
        try:
            await ready_pid(unit, 2)
        finally:
            pinging.cancel()
    finally:
        stranger.close()
        await stop_unit(unit, run)
    log = events(tmp_path)
    kinds = [e["event"] for e in log]
    assert kinds[:6] == ["started", "ready", "watchdog_timeout", "died", "base_stop", "started"]
    assert log[3]["how"] == "killed by SIGABRT"
    assert log[2]["silent_s"] >= FAST.watchdog_s
    assert unit.watchdog_kills == 1
    # PYTHONFAULTHANDLER=1, as in the unit: the journal shows where it froze.
    assert "Fatal Python error: Aborted" in (tmp_path / "daemon.log").read_text()


async def ping_forever(sock: socket.socket, path: Path) -> None:
    while True:
        sock.sendto(b"WATCHDOG=1", str(path))
        await asyncio.sleep(0.05)


async def test_exit_status_78_is_not_restarted(tmp_path: Path, event_log: EventLog) -> None:
    unit = make_unit(tmp_path, event_log, broken=True)
    async with asyncio.timeout(60):
        await unit.run()
    assert unit.starts == 1
    assert unit.exit_code == 78
    assert unit.failed == "exit status 78 prevents a restart"
    kinds = [e["event"] for e in events(tmp_path)]
    assert kinds == ["started", "died", "base_stop", "not_restarted"]
    log = (tmp_path / "daemon.log").read_text()
    assert re.search(r"robot\.yaml: nav\.center\.0: .*finite", log) or "bogus: unknown key" in log


async def test_a_crash_before_ready_is_restarted_like_any_failure(
    tmp_path: Path, event_log: EventLog
) -> None:
    unit = make_unit(tmp_path, event_log)
    unit.command = [sys.executable, "-c", "raise SystemExit(3)"]
    run = asyncio.create_task(unit.run())
    try:
        async with asyncio.timeout(60):
            await unit.changes.wait_until(lambda: unit.starts >= 3)
    finally:
        await stop_unit(unit, run)
    died = [e for e in events(tmp_path) if e["event"] == "died"]
    assert [e["how"] for e in died[:2]] == ["exit status 3", "exit status 3"]


SIMULATOR = r"""
import asyncio, os, sys
from pathlib import Path
from robotd.sim.supervisor import DaemonUnit, EventLog, UnitSettings

async def main(directory):
    unit = DaemonUnit(
        "lyon", [sys.executable, "-m", "robotd", "--config", str(directory / "robot.yaml")], [],
        directory=directory, settings=UnitSettings.shipped(), events=EventLog(None),
    )
    run = asyncio.create_task(unit.run())
    await unit.ready.wait()
    print(unit.pid, flush=True)
    await run

asyncio.run(main(Path(sys.argv[1])))
"""


@pytest.fixture
async def simulator(tmp_path: Path) -> AsyncIterator[asyncio.subprocess.Process]:
    light_config(tmp_path / "robot.yaml", tmp_path / "state")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-c",
        SIMULATOR,
        str(tmp_path),
        stdout=asyncio.subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    yield proc
    if proc.returncode is None:
        proc.kill()
    await proc.communicate()


async def test_a_killed_simulator_leaves_no_daemon_behind(
    simulator: asyncio.subprocess.Process,
) -> None:
    assert simulator.stdout is not None
    async with asyncio.timeout(60):
        daemon = int(await simulator.stdout.readline())
    pidfd = os.pidfd_open(daemon)
    try:
        simulator.kill()
        await simulator.wait()
        loop = asyncio.get_running_loop()
        gone = loop.create_future()
        loop.add_reader(pidfd, gone.set_result, None)
        try:
            async with asyncio.timeout(30):
                await gone
        finally:
            loop.remove_reader(pidfd)
    finally:
        os.close(pidfd)
