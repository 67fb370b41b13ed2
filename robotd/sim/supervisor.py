"""The simulator plays systemd's part: each robot's daemon runs as ``deploy/robotd.service``
would run it, with the settings read from that file.

:class:`DaemonUnit` starts the daemon with ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` set,
reads its notify messages (READY, WATCHDOG, STATUS; from the main process only, as
``NotifyAccess=main``), and when the daemon dies or misses its watchdog it does what systemd
does: a frozen daemon gets SIGABRT (with SIGCONT, so that a stopped one takes it) and SIGKILL
after ``TimeoutAbortSec=``; the rest of its process group gets SIGTERM then SIGKILL
(``KillMode=control-group``); ``ExecStopPost=`` runs ``robotd base stop`` on the robot's
config; and ``Restart=on-failure`` starts it again after ``RestartSec=``, unless it exited
with a status in ``RestartPreventExitStatus=`` (78, a broken config) or cleanly.

Every daemon is started through ``python -m robotd.systemd`` so that it dies with the
simulator, even one killed with SIGKILL. What happens is written, with monotonic stamps
(the clock of the world's truth and of the daemons' messages), to an :class:`EventLog`.
"""

from __future__ import annotations

import array
import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import struct
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from robotd.sim.notify import Changes

UNIT_FILE = Path(__file__).resolve().parents[2] / "deploy" / "robotd.service"
GROUP_POLL_S = 0.02
"""How often a process group is looked at while it is being emptied (no cgroups here)."""
STOP_POST_TIMEOUT_S = 10.0


# -- the unit file ---------------------------------------------------------------------


def read_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """A systemd unit file's ``[Section]`` → key → values (a key may repeat), as
    systemd.syntax(7) reads it: comments start with ``#`` or ``;``, a trailing backslash
    continues a line."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        key, sep, value = line.partition("=")
        if not sep or current is None:
            raise ValueError(f"not a unit file line: {raw!r}")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


_SPAN_UNITS = {
    "us": 1e-6,
    "ms": 1e-3,
    "": 1.0,
    "s": 1.0,
    "sec": 1.0,
    "m": 60.0,
    "min": 60.0,
    "h": 3600.0,
    "hr": 3600.0,
}
_SPAN_TOKEN = re.compile(r"\s*([0-9]*\.?[0-9]+)\s*([a-z]*)")


def parse_timespan(text: str) -> float | None:
    """A systemd time span (``2``, ``500ms``, ``1min 30s``) in seconds; None for
    ``infinity`` (systemd.time(7))."""
    text = text.strip()
    if text == "infinity":
        return None
    total, pos = 0.0, 0
    while pos < len(text):
        match = _SPAN_TOKEN.match(text, pos)
        if match is None or match.group(2) not in _SPAN_UNITS:
            raise ValueError(f"not a time span: {text!r}")
        total += float(match.group(1)) * _SPAN_UNITS[match.group(2)]
        pos = match.end()
    if pos == 0:
        raise ValueError(f"not a time span: {text!r}")
    return total


@dataclass(frozen=True)
class UnitSettings:
    """What ``deploy/robotd.service`` asks of systemd, as the simulator applies it."""

    watchdog_s: float | None
    """``WatchdogSec=``; None: no watchdog."""
    restart_s: float
    """``RestartSec=``."""
    abort_timeout_s: float
    """``TimeoutAbortSec=``: SIGKILL this long after the watchdog's SIGABRT."""
    stop_timeout_s: float
    """``TimeoutStopSec=``: SIGKILL this long after SIGTERM."""
    restart_prevent: frozenset[int]
    """``RestartPreventExitStatus=``."""
    stop_post: tuple[str, ...]
    """The arguments of ``ExecStopPost=`` after the ``robotd`` executable."""
    config: str
    """The config ``ExecStart=`` runs (``--config``), as the unit names it."""

    @classmethod
    def from_unit(cls, text: str) -> UnitSettings:
        service = read_unit(text).get("Service", {})

        def last(key: str, default: str) -> str:
            return service.get(key, [default])[-1]

        stop_timeout = parse_timespan(last("TimeoutStopSec", "90s"))
        stop_timeout_s = 90.0 if stop_timeout is None else stop_timeout
        abort = parse_timespan(last("TimeoutAbortSec", last("TimeoutStopSec", "90s")))
        watchdog = parse_timespan(last("WatchdogSec", "0"))
        stop_post = last("ExecStopPost", "").lstrip("-@:+!").split()
        start = last("ExecStart", "").split()
        config = start[start.index("--config") + 1] if "--config" in start[:-1] else ""
        return cls(
            watchdog_s=watchdog or None,
            restart_s=parse_timespan(last("RestartSec", "100ms")) or 0.0,
            abort_timeout_s=stop_timeout_s if abort is None else abort,
            stop_timeout_s=stop_timeout_s,
            restart_prevent=frozenset(
                int(v)
                for values in service.get("RestartPreventExitStatus", [])
                for v in values.split()
            ),
            stop_post=tuple(stop_post[1:]),
            config=config,
        )

    @classmethod
    def shipped(cls) -> UnitSettings:
        return cls.from_unit(UNIT_FILE.read_text())


# -- what happened ---------------------------------------------------------------------


class EventLog:
    """JSON lines ``{"t", "robot", "event", ...}``: faults injected and the supervisor's
    actions, stamped with ``time.monotonic()``; flushed at once (a killed run keeps them)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._file: IO[str] | None = path.open("w") if path is not None else None
        self.records: list[dict[str, Any]] = []

    def write(self, robot: str, event: str, **fields: Any) -> dict[str, Any]:
        record = {"t": time.monotonic(), "robot": robot, "event": event, **fields}
        self.records.append(record)
        if self._file is not None:
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def read_events(path: Path) -> list[dict[str, Any]]:
    """An event log read back (a missing file is an empty log; the last line of a killed
    simulator's log may be cut off, and is left out)."""
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        return []
    records = []
    for n, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if n != len(lines) - 1:
                raise
    return records


def leftover_processes(marker: str) -> list[int]:
    """Processes other than this one whose NOTIFY_SOCKET lies under ``marker`` (a run's
    folder): what is left of a run's daemons, since their children inherit it."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue  # gone meanwhile, or not ours
        for var in environ:
            if var.startswith(b"NOTIFY_SOCKET=") and var[14:].decode(errors="replace").startswith(
                marker
            ):
                found.append(int(entry.name))
                break
    return sorted(found)


def group_members(pgid: int) -> list[int]:
    """The processes of a process group that have not exited. A zombie has: it only waits
    to be reaped by whoever adopted it (in a container that may be a slow init), and a
    cgroup under systemd, which reaps at once, would be empty."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":  # state, ppid, pgrp
            members.append(int(entry.name))
    return sorted(members)


def describe_exit(returncode: int) -> str:
    if returncode < 0:
        return f"killed by {signal.Signals(-returncode).name}"
    return f"exit status {returncode}"


# -- one daemon under supervision --------------------------------------------------------


def _receive_notify(sock: socket.socket) -> list[tuple[int, bytes]]:
    """Every datagram waiting on a notify socket, with its sender's pid (SCM_CREDENTIALS)."""
    out: list[tuple[int, bytes]] = []
    creds_size = struct.calcsize("3i")
    while True:
        try:
            data, ancillary, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(creds_size))
        except (BlockingIOError, InterruptedError):
            return out
        pid = 0
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = array.array("i", payload[:creds_size])[0]
        out.append((pid, data))


class DaemonUnit:
    """One robot's daemon, run as ``deploy/robotd.service`` would run it (module docstring).

    ``run()`` is the unit's life: start, watch, clean up after every death, restart, until
    :meth:`stop` or a death that is not restarted. ``ready`` is set while the running
    incarnation has said READY=1.
    """

    def __init__(
        self,
        robot: str,
        command: Sequence[str],
        stop_post: Sequence[str],
        *,
        directory: Path,
        settings: UnitSettings,
        events: EventLog,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.robot = robot
        self.command = list(command)
        self.stop_post = list(stop_post)
        self.settings = settings
        self.events = events
        self.env = dict(os.environ if env is None else env)
        self.log_path = directory / "daemon.log"
        self.notify_path = directory / "notify.sock"
        self.process: asyncio.subprocess.Process | None = None
        self.starts = 0
        self.ready = asyncio.Event()
        self.ready_count = 0
        self.status = ""
        self.exit_code: int | None = None
        """How the last incarnation ended (asyncio's returncode: negative = signal)."""
        self.failed = ""
        """Why the unit gave up (not restarted), empty while it runs or restarts."""
        self.watchdog_kills = 0
        self._stop = asyncio.Event()
        self._pinged = asyncio.Event()
        self._last_ping: float | None = None
        self._stopping = False
        self._sock: socket.socket | None = None
        self.changes = Changes()
        """Notified after every event of this unit (started, ready, died, ...)."""

    def _event(self, event: str, **fields: Any) -> None:
        self.events.write(self.robot, event, **fields)
        self.changes.notify()

    @property
    def pid(self) -> int | None:
        proc = self.process
        return proc.pid if proc is not None and proc.returncode is None else None

    @property
    def alive(self) -> bool:
        return self.pid is not None

    # -- lifecycle -------------------------------------------------------------------

    async def run(self) -> None:
        self._open_notify()
        try:
            while not self._stop.is_set():
                returncode, watchdog = await self._run_once()
                if self._stop.is_set():
                    return
                restart, why = self._restart_decision(returncode, watchdog)
                if not restart:
                    self.failed = why
                    self._event("not_restarted", why=why)
                    return
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(self.settings.restart_s):
                        await self._stop.wait()
        finally:
            self._close_notify()

    def _restart_decision(self, returncode: int, watchdog: bool) -> tuple[bool, str]:
        """``Restart=on-failure``: a watchdog timeout, an unclean signal or a non-zero exit
        status, except those of ``RestartPreventExitStatus=``."""
        if watchdog:
            return True, "watchdog timeout"
        if returncode in self.settings.restart_prevent:
            return False, f"exit status {returncode} prevents a restart"
        clean_signals = {signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGPIPE}
        if returncode == 0 or (returncode < 0 and -returncode in clean_signals):
            return False, f"{describe_exit(returncode)}: a clean end"
        return True, describe_exit(returncode)

    async def stop(self) -> None:
        """``systemctl stop``: SIGTERM, SIGKILL after ``TimeoutStopSec=``; no restart."""
        self._stop.set()

    async def _run_once(self) -> tuple[int, bool]:
        proc = await self._spawn()
        self._event("started", pid=proc.pid, start=self.starts)
        waiter = asyncio.ensure_future(proc.wait())
        dog = asyncio.ensure_future(self._watchdog())
        stopper = asyncio.ensure_future(self._stop.wait())
        watchdog = False
        try:
            done, _ = await asyncio.wait(
                {waiter, dog, stopper}, return_when=asyncio.FIRST_COMPLETED
            )
            if waiter not in done:
                if dog in done:
                    watchdog = True
                    await self._abort(proc, waiter)
                else:
                    await self._terminate(proc, waiter)
            returncode = await waiter
        finally:
            for task in (dog, stopper, waiter):
                task.cancel()
            if proc.returncode is None:  # cancelled: leave nothing running behind us
                self._signal_group(proc.pid, signal.SIGKILL)
        self.exit_code = returncode
        self.ready.clear()
        self._event(
            "died",
            pid=proc.pid,
            how=describe_exit(returncode),
            returncode=returncode,
            watchdog=watchdog,
        )
        await self._empty_group(proc.pid)
        await self._run_stop_post()
        return returncode, watchdog

    async def _spawn(self) -> asyncio.subprocess.Process:
        env = dict(self.env)
        env["NOTIFY_SOCKET"] = str(self.notify_path)
        # The unit's Environment=PYTHONFAULTHANDLER=1 (its other variables are paths of a
        # real robot): a watchdog abort prints where the daemon froze.
        env["PYTHONFAULTHANDLER"] = "1"
        env.pop("WATCHDOG_PID", None)
        if self.settings.watchdog_s is not None:
            env["WATCHDOG_USEC"] = str(round(self.settings.watchdog_s * 1e6))
        else:
            env.pop("WATCHDOG_USEC", None)
        self._last_ping = None
        self._stopping = False
        self.ready.clear()
        self.starts += 1
        with self.log_path.open("ab") as log:
            log.write(f"--- robotd sim: start {self.starts} of {self.robot}\n".encode())
            log.flush()
            self.process = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "robotd.systemd",
                str(os.getpid()),
                *self.command,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                env=env,
                start_new_session=True,
            )
        return self.process

    async def _watchdog(self) -> None:
        """Returns when the daemon missed its watchdog: armed by READY=1 or the first ping,
        as systemd arms it, and disarmed by STOPPING=1."""
        limit = self.settings.watchdog_s
        if limit is None:
            await asyncio.Event().wait()
            return
        while True:
            self._pinged.clear()
            last = self._last_ping
            if last is None or self._stopping:
                await self._pinged.wait()
                continue
            remaining = last + limit - time.monotonic()
            if remaining <= 0.0:
                self.watchdog_kills += 1
                self._event("watchdog_timeout", pid=self.pid, silent_s=time.monotonic() - last)
                return
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._pinged.wait()

    async def _abort(self, proc: asyncio.subprocess.Process, waiter: asyncio.Future[int]) -> None:
        """The watchdog's kill: WatchdogSignal= (SIGABRT) to the whole group, SIGCONT so a
        stopped process takes it, SIGKILL after ``TimeoutAbortSec=``."""
        self._signal_group(proc.pid, signal.SIGABRT, signal.SIGCONT)
        await self._kill_after(proc, waiter, self.settings.abort_timeout_s)

    async def _terminate(
        self, proc: asyncio.subprocess.Process, waiter: asyncio.Future[int]
    ) -> None:
        """A stop: SIGTERM (and SIGCONT) to the main process, SIGKILL after TimeoutStopSec=."""
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)
            os.kill(proc.pid, signal.SIGCONT)
        await self._kill_after(proc, waiter, self.settings.stop_timeout_s)

    async def _kill_after(
        self, proc: asyncio.subprocess.Process, waiter: asyncio.Future[int], timeout_s: float
    ) -> None:
        done, _ = await asyncio.wait({waiter}, timeout=timeout_s)
        if not done:
            self._event("sigkill", pid=proc.pid, after_s=timeout_s)
            self._signal_group(proc.pid, signal.SIGKILL)

    @staticmethod
    def _signal_group(pgid: int, *signals: signal.Signals) -> None:
        for sig in signals:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, sig)

    async def _empty_group(self, pgid: int) -> None:
        """KillMode=control-group: what is left of the daemon's process group (the pool
        worker, should PR_SET_PDEATHSIG have failed) gets SIGTERM, then SIGKILL; systemd
        runs ExecStopPost= once the group is empty."""
        deadline = time.monotonic() + self.settings.stop_timeout_s
        sent: signal.Signals | None = None
        while True:
            members = group_members(pgid)
            if not members:
                return
            if sent is None:
                self._event("leftovers", pgid=pgid, pids=members)
                self._signal_group(pgid, signal.SIGTERM, signal.SIGCONT)
                sent = signal.SIGTERM
            elif sent is signal.SIGTERM and time.monotonic() > deadline:
                self._signal_group(pgid, signal.SIGKILL)
                sent = signal.SIGKILL
            await asyncio.sleep(GROUP_POLL_S)

    async def _run_stop_post(self) -> None:
        """ExecStopPost=: ``robotd base stop`` on this robot's config, after every death."""
        if not self.stop_post:
            return
        started = time.monotonic()
        env = {k: v for k, v in self.env.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
        proc = await asyncio.create_subprocess_exec(
            *self.stop_post,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
        )
        try:
            async with asyncio.timeout(STOP_POST_TIMEOUT_S):
                output, _ = await proc.communicate()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            output, _ = await proc.communicate()
        returncode = proc.returncode if proc.returncode is not None else -signal.SIGKILL
        tail = output.decode(errors="replace").strip().splitlines()[-3:]
        self._event(
            "base_stop",
            returncode=returncode,
            took_s=time.monotonic() - started,
            output=tail,
        )

    # -- notify socket -----------------------------------------------------------------

    def _open_notify(self) -> None:
        self.notify_path.unlink(missing_ok=True)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        sock.bind(str(self.notify_path))
        self._sock = sock
        asyncio.get_running_loop().add_reader(sock.fileno(), self._on_notify)

    def _close_notify(self) -> None:
        if self._sock is not None:
            asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None

    def _on_notify(self) -> None:
        if self._sock is None:
            return
        for pid, data in _receive_notify(self._sock):
            if pid != self.pid:
                continue  # NotifyAccess=main
            for line in data.decode(errors="replace").split("\n"):
                self._notified(line)

    def _notified(self, line: str) -> None:
        now = time.monotonic()
        if line == "READY=1":
            self.ready_count += 1
            self._event("ready", pid=self.pid)
            self.ready.set()
            self._last_ping = now
            self._pinged.set()
        elif line == "WATCHDOG=1":
            self._last_ping = now
            self._pinged.set()
        elif line == "STOPPING=1":
            self._stopping = True
            self._pinged.set()
        elif line.startswith("STATUS="):
            self.status = line[len("STATUS=") :]
