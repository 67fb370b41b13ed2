"""Pseudo-terminal pairs standing in for USB serial devices.

The emulator holds the master side; the driver opens the slave through a stable symlink
(``/tmp/.../rplidar`` -> ``/dev/pts/N``), as it would open ``/dev/rplidar``. ``vanish()``
closes the pair and removes the link (an unplugged adapter: the driver's reads fail with
EIO and reopening fails until ``reappear()`` makes a fresh pair behind the same link).

Unplugging is the USB device going away, as a real adapter does: the kernel hangs up the
open tty (reads fail) and udev removes the device node and its symlink. (An adapter that
stays enumerated while the device behind it stops answering is a different fault: the
emulators' ``freeze``.)

The pair keeps its own slave fd open so that a driver closing and reopening the port does
not hang up the master. ``corrupt_out`` / ``corrupt_in`` damage the bytes going to the
driver and to the emulator, like a noisy cable (:class:`LineNoise` is one such corruptor).
"""

from __future__ import annotations

import asyncio
import os
import random
import tty
from collections.abc import Callable
from pathlib import Path

from robotd.drivers.serial import FdStream, PortClosed

Corruptor = Callable[[bytes], bytes]


class PtyPort:
    """The device end of a fake serial port. Create it inside the running loop."""

    def __init__(self, link: str | Path | None = None) -> None:
        self.link = Path(link) if link is not None else None
        self.generation = 0
        """Increments on every (re)appearance: a new device power-up for the emulator."""
        self.corrupt_out: Corruptor | None = None
        self.corrupt_in: Corruptor | None = None
        self._master = -1
        self._slave = -1
        self._slave_name = ""
        self._stream: FdStream | None = None
        self._up = asyncio.Event()
        self._open()

    @property
    def path(self) -> str:
        """What the driver opens: the symlink if one was asked for, else the slave device."""
        return str(self.link) if self.link is not None else self._slave_name

    @property
    def present(self) -> bool:
        return self._stream is not None

    def _open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline, before anyone writes
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            tmp.unlink(missing_ok=True)
            os.symlink(self._slave_name, tmp)
            os.replace(tmp, self.link)
        self._stream = FdStream(master)
        self.generation += 1
        self._up.set()

    def vanish(self) -> None:
        """Unplug: close both ends and remove the link."""
        if self._stream is None:
            return
        if self.link is not None:
            self.link.unlink(missing_ok=True)
        self._stream.close()
        self._stream = None
        self._up.clear()
        os.close(self._master)
        os.close(self._slave)
        self._master = self._slave = -1

    def reappear(self) -> None:
        """Plug back in: a fresh pty pair behind the same link."""
        if self._stream is None:
            self._open()

    def close(self) -> None:
        self.vanish()

    async def read(self) -> bytes:
        """Bytes the driver wrote; while unplugged, waits for the device to reappear."""
        while True:
            stream = self._stream
            if stream is None:
                await self._up.wait()
                continue
            try:
                data = await stream.read()
            except PortClosed:
                if stream is self._stream:
                    raise
                continue
            return self.corrupt_in(data) if self.corrupt_in is not None else data

    def write(self, data: bytes) -> bool:
        """Send bytes to the driver; dropped (False) while unplugged."""
        stream = self._stream
        if stream is None:
            return False
        if self.corrupt_out is not None:
            data = self.corrupt_out(data)
        try:
            stream.write(data)
        except PortClosed:
            return False
        return True

    @property
    def bytes_dropped(self) -> int:
        return self._stream.bytes_dropped if self._stream is not None else 0


class LineNoise:
    """Damages some of the chunks written through a pty, the ways a bad cable would (a
    ``corrupt_out`` / ``corrupt_in`` of :class:`PtyPort`).

    Each call is one write (an emulator burst or packet); with probability ``rate`` one
    fault is injected: random garbage inserted, the tail truncated, one bit flipped, or
    the last byte (a checksum, for a Kobuki packet) altered.
    """

    KINDS = ("garbage", "truncate", "flip", "checksum")

    def __init__(self, seed: int, rate: float, kinds: tuple[str, ...] = KINDS) -> None:
        self.rng = random.Random(seed)
        self.rate = rate
        self.kinds = kinds
        self.enabled = True
        self.faults = 0
        self.by_kind: dict[str, int] = dict.fromkeys(kinds, 0)

    def __call__(self, data: bytes) -> bytes:
        if not self.enabled or not data or self.rng.random() >= self.rate:
            return data
        kind = self.rng.choice(self.kinds)
        self.faults += 1
        self.by_kind[kind] += 1
        buf = bytearray(data)
        at = self.rng.randrange(len(buf))
        if kind == "garbage":
            buf[at:at] = self.rng.randbytes(self.rng.randint(1, 16))
        elif kind == "truncate":
            del buf[max(1, at) :]
        elif kind == "flip":
            buf[at] ^= 1 << self.rng.randrange(8)
        else:
            buf[-1] ^= self.rng.randint(1, 255)
        return bytes(buf)
