"""sd_notify over NOTIFY_SOCKET, written directly (the PyPI sdnotify package is unmaintained),
and the process lifetimes a unit gives: children that die with their parent.

Outside systemd (no NOTIFY_SOCKET) every notify call is a no-op, so the daemon runs the same
way from a terminal, a test or a unit.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket

PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal the kernel sends a process when its parent dies."""


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET") if address is None else address
        if addr and addr.startswith("@"):
            addr = "\0" + addr[1:]  # abstract namespace
        self._address = addr or None
        self._sock: socket.socket | None = None
        self.sent: list[str] = []

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=VALUE`` fields in one datagram; False if systemd is not listening."""
        if self._address is None:
            return False
        message = "\n".join(fields)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(message.encode(), self._address)
        except OSError:
            return False
        self.sent.append(message)
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval() -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), if systemd asked for them."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return max(int(usec) / 2e6, 0.05)
    except ValueError:
        return None


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """Have the kernel send this process ``sig`` the moment ``parent_pid`` (its parent) dies.

    PR_SET_PDEATHSIG (Linux): nothing to poll, and it works whatever killed the parent,
    SIGKILL and the OOM killer included. The kernel ties it to the parent *thread* that
    forked us, so the parent must fork from a thread that lives as long as it does (the
    daemon's and the launcher's event-loop threads are their main threads). It survives
    ``exec``. If the parent is already gone when this runs, ``sig`` comes at once.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if os.getppid() != parent_pid:  # died between our fork and the prctl
        os.kill(os.getpid(), sig)


def exec_dying_with_parent(argv: list[str]) -> None:
    """``python -m robotd.systemd PARENT_PID COMMAND...``: become COMMAND, which then dies
    with PARENT_PID (the simulator starts its daemons so: none outlives the simulator, even
    one killed with SIGKILL). ``exec`` keeps the pid, so the parent's child is COMMAND."""
    if len(argv) < 2 or not argv[0].isdigit():
        raise SystemExit("usage: python -m robotd.systemd PARENT_PID COMMAND [ARG...]")
    die_with_parent(int(argv[0]))
    os.execvp(argv[1], argv[1:])


if __name__ == "__main__":
    import sys

    exec_dying_with_parent(sys.argv[1:])
