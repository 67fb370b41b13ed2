"""Shared helpers of the driver tests: running tasks, awaiting device events, the daemon in a
subprocess."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
from collections.abc import AsyncIterator, Coroutine
from pathlib import Path
from typing import Any

from robotd.aio import cancel_and_wait
from robotd.bus import Subscription
from robotd.messages import DeviceStatus
from tests.support import ROOT

WAIT_S = 10.0
"""Generous: the machine is shared; this only bounds a test that would otherwise hang."""


@contextlib.asynccontextmanager
async def running(*coros: Coroutine[Any, Any, None]) -> AsyncIterator[list[asyncio.Task[None]]]:
    """Run coroutines as tasks; on exit cancel them last-first (drivers before emulators)
    and re-raise anything one of them died of (a crashed driver fails the test)."""
    tasks = [asyncio.create_task(c, name=f"test-task-{i}") for i, c in enumerate(coros)]
    try:
        yield tasks
    finally:
        await cancel_and_wait(*reversed(tasks))


async def device_event(sub: Subscription[DeviceStatus], device: str, up: bool) -> DeviceStatus:
    async with asyncio.timeout(WAIT_S):
        while True:
            ev = await sub.get()
            if ev.device == device and ev.up == up:
                return ev


class DaemonProcess:
    """The real ``robotd`` daemon in a subprocess, its pipeline only the given plugins, on
    the devices at the given ports: for the faults that happen to a process (SIGSTOP,
    SIGKILL, a restart). Its log lines (console format) are collected in ``lines``."""

    def __init__(self, directory: Path, pipeline: list[str], devices: dict[str, Any]) -> None:
        self.directory = directory
        self.config = directory / "robot.yaml"
        config = {
            "name": "lyon",
            "state_dir": str(directory / "state"),
            "pipeline": pipeline,
            "critical": [p for p in pipeline if p == "kobuki"],
            "devices": devices,
        }
        self.config.write_text(json.dumps(config))  # JSON is YAML
        self.proc: asyncio.subprocess.Process | None = None
        self.lines: list[str] = []
        self._reader: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "robotd",
            "--config",
            str(self.config),
            "--log-format",
            "console",
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        self._reader = asyncio.create_task(self._read(), name="daemon-log")

    async def _read(self) -> None:
        assert self.proc is not None
        assert self.proc.stderr is not None
        async for raw in self.proc.stderr:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def logged(self, text: str) -> int:
        return sum(text in line for line in self.lines)

    def send(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    async def stop(self, sig: int = signal.SIGTERM) -> int:
        """Send ``sig`` (if still running) and wait for the exit; returns its status."""
        assert self.proc is not None
        if self.proc.returncode is None:
            self.proc.send_signal(sig)
        async with asyncio.timeout(WAIT_S):
            code = await self.proc.wait()
            if self._reader is not None:
                await self._reader
        return code
