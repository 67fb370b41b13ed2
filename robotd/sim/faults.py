"""Faults injected into a simulated run (``robotd sim --faults FILE.yaml``) and what they did,
measured against the world's ground truth.

A fault file is a schedule per robot and time (seconds after the centre was clicked)::

    faults:
      - {robot: lyon, at: 30, kind: kill}                  # SIGKILL
      - {robot: nevers, at: 34, kind: stop, duration: 6}   # SIGSTOP, SIGCONT after 6 s
      - {robot: auckland, at: 38, kind: lidar_unplug, duration: 5}
      - {robot: lyon, at: 60, kind: base_unplug, duration: 3}
      - {robot: nevers, at: 70, kind: peers_cut, duration: 10}
      - {robot: auckland, at: 80, kind: noise, port: base, duration: 5, rate: 0.2}

The process faults go to the daemon under its :class:`~robotd.sim.supervisor.DaemonUnit`
(which then does what systemd would); the device faults use the emulators' hooks
(:class:`DeviceFaults`, which :class:`~robotd.sim.emulators.Emulators` is: an unplugged
adapter vanishes with its link, line noise damages writes both ways); a robot's peer links
run through :class:`PeerLinks`, loopback proxies that a cut stops dead in both directions
(a partition: no byte flows, nothing is closed), as soon as the schedule has a
``peers_cut``. Every fault is written to the run's event log.

This module is the live half, which runs beside the daemons (asyncio, signals, sockets);
:mod:`robotd.sim.fault_scores` is the pure half that scores a finished run's faults from its
files, so that a report can be rescored without any of this.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import signal
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robotd.config import ConfigError
from robotd.sim.supervisor import DaemonUnit, EventLog

FaultKind = Literal["kill", "stop", "lidar_unplug", "base_unplug", "peers_cut", "noise"]
PROCESS_FAULTS = ("kill", "stop")


class Fault(BaseModel):
    """One fault of the schedule."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: str
    at: float = Field(ge=0.0)
    """Seconds after the centre was clicked (the start of the mission's motion)."""
    kind: FaultKind
    duration: float | None = Field(None, gt=0.0)
    """Seconds the fault lasts; every kind but ``kill`` needs it."""
    port: Literal["lidar", "base"] | None = None
    """The port of a ``noise`` burst."""
    rate: float = Field(0.2, gt=0.0, le=1.0)
    """``noise``: the share of the writes on the cable (either way) that get damaged."""

    @model_validator(mode="after")
    def _fits_its_kind(self) -> Fault:
        if self.kind == "kill" and self.duration is not None:
            raise ValueError("a kill has no duration")
        if self.kind != "kill" and self.duration is None:
            raise ValueError(f"a {self.kind} needs a duration")
        if (self.kind == "noise") != (self.port is not None):
            raise ValueError("port is for noise (and noise needs one: lidar or base)")
        return self

    @property
    def end(self) -> float:
        return self.at + (self.duration or 0.0)


class FaultFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    faults: list[Fault] = Field(default_factory=list)


def load_faults(path: Path, robots: Sequence[str]) -> list[Fault]:
    """The schedule in ``path`` for a run of ``robots``; ConfigError lines name what is wrong."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError([f"{path}: cannot read: {exc}"]) from None
    try:
        faults = FaultFile.model_validate(data if data is not None else {}).faults
    except ValidationError as exc:
        raise ConfigError(
            [
                f"{path}: {'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}"
                for e in exc.errors()
            ]
        ) from None
    unknown = [
        f"{path}: faults.{i}.robot: no robot {f.robot!r} in this run ({', '.join(robots)})"
        for i, f in enumerate(faults)
        if f.robot not in robots
    ]
    if unknown:
        raise ConfigError(unknown)
    return sorted(faults, key=lambda f: f.at)


# -- injection -------------------------------------------------------------------------


Device = Literal["lidar", "base"]


class DeviceFaults(Protocol):
    """The emulators' fault hooks (robot index, device, seconds); each undoes itself."""

    def unplug(self, robot: int, device: Device, seconds: float) -> None: ...

    def line_noise(
        self, robot: int, device: Device, seconds: float, rate: float = 0.2, seed: int = 0
    ) -> object: ...


@dataclass
class _Link:
    """One ordered pair's proxy: the dialling robot ``src`` reaches ``dst`` through it."""

    src: str
    dst: str
    target_port: int
    open: asyncio.Event = field(default_factory=asyncio.Event)
    server: asyncio.Server | None = None
    tasks: set[asyncio.Task[None]] = field(default_factory=set)


class PeerLinks:
    """Loopback TCP proxies, one per ordered pair of robots, that a fault can cut.

    Robot A's config names peer B at ``port(A, B)``; the proxy there forwards to B's own
    port. While A or B is cut, no byte moves on their links in either direction and a new
    connection is held unanswered: what a network partition looks like to TCP (the peers
    notice by their write, handshake and silence timeouts, not by a close).
    """

    def __init__(self, ports: Mapping[str, int]) -> None:
        self._links = {(a, b): _Link(a, b, ports[b]) for a in ports for b in ports if a != b}
        self._cuts: dict[str, int] = dict.fromkeys(ports, 0)
        self._ports: dict[tuple[str, str], int] = {}

    async def start(self) -> None:
        for key, link in self._links.items():
            link.open.set()
            link.server = await asyncio.start_server(
                functools.partial(self._accept, link), "127.0.0.1", 0
            )
            self._ports[key] = link.server.sockets[0].getsockname()[1]

    def port(self, src: str, dst: str) -> int:
        """Where ``src`` dials to reach ``dst``."""
        return self._ports[(src, dst)]

    def cut(self, robot: str) -> None:
        self._cuts[robot] += 1
        self._update()

    def heal(self, robot: str) -> None:
        self._cuts[robot] = max(0, self._cuts[robot] - 1)
        self._update()

    def _update(self) -> None:
        for (a, b), link in self._links.items():
            if self._cuts[a] or self._cuts[b]:
                link.open.clear()
            else:
                link.open.set()

    async def close(self) -> None:
        for link in self._links.values():
            if link.server is not None:
                link.server.close()
            for task in list(link.tasks):
                task.cancel()
        for link in self._links.values():
            if link.tasks:
                await asyncio.gather(*link.tasks, return_exceptions=True)
            if link.server is not None:
                await link.server.wait_closed()

    async def _accept(
        self, link: _Link, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None
        link.tasks.add(task)
        upstream: asyncio.StreamWriter | None = None
        try:
            await link.open.wait()  # a partition holds a new connection unanswered
            up_reader, upstream = await asyncio.open_connection("127.0.0.1", link.target_port)
            async with asyncio.TaskGroup() as tg:
                forward = tg.create_task(self._pump(link, reader, upstream))
                back = tg.create_task(self._pump(link, up_reader, writer))
                forward.add_done_callback(lambda _: back.cancel())
                back.add_done_callback(lambda _: forward.cancel())
        except (OSError, asyncio.IncompleteReadError):
            pass
        finally:
            for w in (writer, upstream):
                if w is not None:
                    w.close()
            link.tasks.discard(task)

    @staticmethod
    async def _pump(
        link: _Link, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        with contextlib.suppress(OSError):
            while data := await reader.read(65536):
                await link.open.wait()
                writer.write(data)
                await writer.drain()


@dataclass
class FaultTargets:
    """What the faults act on."""

    names: Sequence[str]
    """Robot names in the world's order (the index the device hooks take)."""
    units: Mapping[str, DaemonUnit]
    devices: DeviceFaults
    links: PeerLinks | None
    seed: int = 0


class FaultRunner:
    """Applies a schedule from ``t0`` on (monotonic clock). What is still active when it is
    cancelled is undone (a stopped daemon continued, cut links healed); unplugged devices
    and noise undo themselves (their hooks)."""

    def __init__(self, faults: Sequence[Fault], targets: FaultTargets, events: EventLog) -> None:
        self.faults = list(faults)
        self.targets = targets
        self.events = events
        self._undo: dict[int, tuple[Fault, Any]] = {}

    async def run(self, t0: float) -> None:
        try:
            async with asyncio.TaskGroup() as tg:
                for i, fault in enumerate(self.faults):
                    tg.create_task(self._one(i, fault, t0), name=f"fault:{i}:{fault.kind}")
        finally:
            for i in list(self._undo):
                self._end(i)

    async def _one(self, i: int, fault: Fault, t0: float) -> None:
        await asyncio.sleep(max(0.0, t0 + fault.at - time.monotonic()))
        pid = self._start(i, fault)
        if pid is None or fault.duration is None:
            return
        self._undo[i] = (fault, pid)
        await asyncio.sleep(max(0.0, t0 + fault.end - time.monotonic()))
        self._end(i)

    def _start(self, i: int, fault: Fault) -> int | None:
        """Apply one fault; the daemon's pid then (0 if it was not running but the fault
        did not need it), None if it was skipped."""
        robot = fault.robot
        index = list(self.targets.names).index(robot)
        fields: dict[str, Any] = {"kind": fault.kind, "index": i, "duration": fault.duration}
        pid = self.targets.units[robot].pid
        if fault.kind in PROCESS_FAULTS:
            if pid is None:
                self.events.write(robot, "fault_skipped", why="daemon not running", **fields)
                return None
            os.kill(pid, signal.SIGKILL if fault.kind == "kill" else signal.SIGSTOP)
            fields["pid"] = pid
        elif fault.kind in ("lidar_unplug", "base_unplug"):
            assert fault.duration is not None
            device: Device = "lidar" if fault.kind == "lidar_unplug" else "base"
            self.targets.devices.unplug(index, device, fault.duration)
        elif fault.kind == "peers_cut":
            if self.targets.links is None:
                raise RuntimeError("peers_cut needs the launcher's PeerLinks")
            self.targets.links.cut(robot)
        else:
            assert fault.port is not None
            assert fault.duration is not None
            self.targets.devices.line_noise(
                index, fault.port, fault.duration, fault.rate, self.targets.seed * 1000 + i
            )
            fields.update(port=fault.port, rate=fault.rate)
        self.events.write(robot, "fault", **fields)
        return pid or 0

    def _end(self, i: int) -> None:
        fault, pid = self._undo.pop(i)
        if fault.kind == "stop":
            if self.targets.units[fault.robot].pid == pid:
                with contextlib.suppress(ProcessLookupError):  # not aborted by the watchdog
                    os.kill(pid, signal.SIGCONT)
        elif fault.kind == "peers_cut":
            assert self.targets.links is not None
            self.targets.links.heal(fault.robot)
        self.events.write(fault.robot, "fault_end", kind=fault.kind, index=i)
