"""The processes of a simulated fleet and their lifecycle: each robot's run (its folder,
its port, its daemon's unit, what it reported), starting the units and stopping them as
``systemctl`` would, the station's process, one request to a control socket.

Kept apart from :mod:`robotd.sim.launcher` (the mission: when to click, when the run is over,
what it printed) so that another driver of a fleet, bench/station.py, starts and stops the
same processes in the same way without running a mission.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import signal
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robotd.sim.report import read_proc_usage
from robotd.sim.supervisor import DaemonUnit, EventLog, UnitSettings

READY_TIMEOUT_S = 120.0
"""First start compiles numba kernels; allow for it on a loaded 2-core machine."""


STATION_STOP_TIMEOUT_S = 20.0


@dataclass
class RobotRun:
    """One simulated robot: its files, its emulators and its daemon's unit."""

    index: int
    name: str
    directory: Path
    port: int
    """The daemon's own listening port."""
    config_path: Path = field(init=False)
    log_path: Path = field(init=False)
    unit: DaemonUnit | None = None
    center_sent_at: float | None = None
    status: dict[str, Any] = field(default_factory=dict)
    devices: dict[str, float] = field(default_factory=dict)
    """What the emulators delivered: lidar revolutions and base packets per second."""
    cpu_by_pid: dict[int, float] = field(default_factory=dict)
    peak_rss_mb: float = 0.0
    exit_code: int | None = None

    def __post_init__(self) -> None:
        self.config_path = self.directory / "robotd.yaml"
        self.log_path = self.directory / "daemon.log"

    @property
    def state_dir(self) -> Path:
        return self.directory / "state"

    @property
    def ctl_socket(self) -> Path:
        return self.state_dir / "robotd.sock"

    @property
    def cpu_s(self) -> float:
        """CPU seconds of every incarnation of the daemon (sampled once a second)."""
        return sum(self.cpu_by_pid.values())

    def sample_usage(self) -> None:
        pid = None if self.unit is None else self.unit.pid
        usage = None if pid is None else read_proc_usage(pid)
        if pid is not None and usage is not None:
            self.cpu_by_pid[pid] = usage[0]
            self.peak_rss_mb = max(self.peak_rss_mb, usage[1])

    @property
    def mission(self) -> dict[str, Any] | None:
        """The mission as the daemon last reported it (``robotd ctl status``)."""
        return mission_of(self.status)


def mission_of(status: Mapping[str, Any]) -> dict[str, Any] | None:
    """``status["mission"]`` (completed, goals_reached, goals_total, detours, gave_up,
    time_s), or what the planner's progress says of it where a daemon has no mission key."""
    mission = status.get("mission")
    if isinstance(mission, dict):
        return mission
    planner = status.get("planner")
    if not isinstance(planner, dict):
        return None
    return {
        "completed": bool(planner.get("done")) and not planner.get("gave_up"),
        "goals_reached": planner.get("reached"),
        "goals_total": planner.get("total"),
        "gave_up": planner.get("gave_up") or "",
    }


async def start_station(out: Path) -> tuple[asyncio.subprocess.Process, str]:
    """``robotd station`` on ``out/station.yaml`` and the ``ws://`` address it printed."""
    log = (out / "station.log").open("wb")
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "robotd",
            "station",
            "--config",
            str(out / "station.yaml"),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=log,
            start_new_session=True,
        )
    finally:
        log.close()
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(READY_TIMEOUT_S):
            line = (await proc.stdout.readline()).decode().strip()
    except TimeoutError:
        line = ""
    if not line.startswith("ws://"):
        proc.kill()
        await proc.wait()
        raise RuntimeError(f"the station did not start; see {out / 'station.log'}")
    return proc, line


async def stop_station(proc: asyncio.subprocess.Process, say: Callable[[str], None]) -> None:
    """SIGTERM to the station, SIGKILL after STATION_STOP_TIMEOUT_S (``say`` tells why)."""
    if proc.returncode is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    try:
        async with asyncio.timeout(STATION_STOP_TIMEOUT_S):
            await proc.wait()
    except TimeoutError:
        say(f"the station did not stop within {STATION_STOP_TIMEOUT_S:.0f} s: killing it")
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


async def ctl_call(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    """One JSON-lines request to a daemon's control socket."""
    reader, writer = await asyncio.open_unix_connection(str(path))
    try:
        writer.write(json.dumps(request).encode() + b"\n")
        await writer.drain()
        line = await reader.readline()
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
    reply = json.loads(line) if line else {"ok": False, "error": "no reply"}
    return reply if isinstance(reply, dict) else {"ok": False, "error": "garbled reply"}


def make_unit(run: RobotRun, settings: UnitSettings, events: EventLog) -> DaemonUnit:
    """The robot's daemon as deploy/robotd.service runs it, on the generated config."""
    robotd = [sys.executable, "-m", "robotd"]
    stop_post = [str(run.config_path) if a == settings.config else a for a in settings.stop_post]
    return DaemonUnit(
        run.name,
        [*robotd, "--config", str(run.config_path)],
        [*robotd, *stop_post],
        directory=run.directory,
        settings=settings,
        events=events,
    )


async def first_ready(run: RobotRun) -> None:
    """The daemon's first READY=1; RuntimeError if its unit failed before it."""
    unit = run.unit
    assert unit is not None
    await unit.changes.wait_until(lambda: unit.ready.is_set() or bool(unit.failed))
    if unit.failed:
        raise RuntimeError(f"{run.name}: {unit.failed} before READY; see {run.log_path}")


async def stop_units(
    runs: Sequence[RobotRun], tasks: Sequence[asyncio.Task[None]], say: Callable[[str], None]
) -> None:
    """``systemctl stop`` every daemon at once (SIGTERM, SIGKILL after TimeoutStopSec=,
    then ``robotd base stop``) and wait for their units to end."""
    for run in runs:
        run.sample_usage()
        if run.unit is not None:
            await run.unit.stop()
    results = await asyncio.gather(*tasks, return_exceptions=True)
    for run, result in zip(runs, results, strict=False):
        if isinstance(result, BaseException) and not isinstance(result, asyncio.CancelledError):
            say(f"{run.name}: supervisor failed: {result!r}")
        if run.unit is not None:
            run.exit_code = run.unit.exit_code


def fleet_runs(out: Path, names: Sequence[str], ports: Sequence[int]) -> list[RobotRun]:
    """Each robot's run in its folder under ``out``, listening on its port. A previous run in
    the same folder must not leak into this one: neither into its scoring nor into a daemon
    that would restore its centre, merge or map (its state and log are cleared)."""
    runs = []
    for i, name in enumerate(names):
        directory = out / name
        directory.mkdir(exist_ok=True)
        shutil.rmtree(directory / "state", ignore_errors=True)
        runs.append(RobotRun(i, name, directory, ports[i]))
        runs[-1].log_path.write_bytes(b"")
    return runs


def start_units(runs: Sequence[RobotRun], events: EventLog) -> list[asyncio.Task[None]]:
    """Every robot's daemon started under its unit (deploy/robotd.service's settings), one
    task per unit."""
    settings = UnitSettings.shipped()
    tasks = []
    for run in runs:
        run.unit = make_unit(run, settings, events)
        tasks.append(asyncio.create_task(run.unit.run(), name=f"unit:{run.name}"))
    return tasks
