"""Serial ports for the drivers: non-blocking file descriptors on the event loop.

pyserial configures the line (baud, 8N1, raw mode) and then the fd is read by a persistent
``add_reader`` callback into a buffer, so a driver awaits "some bytes" rather than a fixed
count: the codecs resynchronise on their own and never need exact reads. A vanished device
(unplugged USB adapter, or the pty master of an emulator closing) shows as ``EIO``/EOF and
surfaces as :class:`PortClosed`, which the drivers answer by reopening with backoff.

Linux ptys have no modem lines, so setting DTR fails with ENOTTY/EINVAL; the RPLidar A1's
motor is switched through DTR, hence :meth:`SerialPort.set_dtr` tolerates that.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import select
from collections.abc import Callable

import serial

from robotd.backoff import backoff_s

MODEM_LINE_UNSUPPORTED = (errno.ENOTTY, errno.EINVAL)


class PortClosed(ConnectionError):
    """The port is gone (device unplugged, pty master closed) or was closed locally."""


class LinkStalled(ConnectionError):
    """The port is open but the device stopped answering: the driver reopens it."""


class FdStream:
    """Buffered async reading and non-blocking writing on one file descriptor.

    ``max_pending`` bounds bytes queued for writing while the other side does not read;
    beyond it, writes are dropped and counted (a UART does not wait for a deaf host).
    The fd is not owned: :meth:`close` only detaches it from the loop.
    """

    def __init__(self, fd: int, max_pending: int = 1 << 16) -> None:
        self.fd = fd
        self.max_pending = max_pending
        self.bytes_read = 0
        self.bytes_written = 0
        self.bytes_dropped = 0
        self._loop = asyncio.get_running_loop()
        self._rx = bytearray()
        self._tx = bytearray()
        self._error: BaseException | None = None
        self._waiter: asyncio.Future[None] | None = None
        self._writing = False
        os.set_blocking(fd, False)
        self._loop.add_reader(fd, self._on_readable)

    @property
    def closed(self) -> bool:
        return self._error is not None

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = exc
            self._loop.remove_reader(self.fd)
            if self._writing:
                self._loop.remove_writer(self.fd)
                self._writing = False
        self._wake()

    def _wake(self) -> None:
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _on_readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(PortClosed(f"read failed: {exc}"))
            return
        if not data:
            # A tty with VMIN = VTIME = 0 also reads 0 bytes when :meth:`read_available`
            # took them first; only a hang-up is the end.
            if self._hung_up():
                self._fail(PortClosed("end of file"))
            return
        self.bytes_read += len(data)
        self._rx += data
        self._wake()

    def _hung_up(self) -> bool:
        poller = select.poll()
        poller.register(self.fd, select.POLLIN)
        return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in poller.poll(0))

    async def read(self) -> bytes:
        """Every byte received since the last call (at least one); PortClosed when gone."""
        while not self._rx:
            if self._error is not None:
                raise PortClosed(str(self._error))
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        data = bytes(self._rx)
        self._rx.clear()
        return data

    def read_available(self) -> bytes:
        """Every byte received so far, taken from the fd now rather than when the loop next
        polls it (possibly none): a loop that did not run for a while (frozen, starved)
        finds the device's backlog here before it decides the device fell silent. A failure
        is kept for the next :meth:`read`. An empty read ends the drain without meaning end
        of file: a tty in raw mode with VMIN = VTIME = 0 (pyserial's ``timeout=0``) returns
        0 bytes when it has none; a hang-up is the reader callback's to notice.
        """
        while self._error is None:
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            except OSError as exc:
                self._fail(PortClosed(f"read failed: {exc}"))
                break
            if not data:
                break
            self.bytes_read += len(data)
            self._rx += data
        data = bytes(self._rx)
        self._rx.clear()
        return data

    def discard_input(self) -> int:
        """Drop buffered input (after a RESET banner, before a new request)."""
        n = len(self._rx)
        self._rx.clear()
        return n

    def write(self, data: bytes) -> None:
        """Queue ``data``; raises PortClosed if the port is gone."""
        if self._error is not None:
            raise PortClosed(str(self._error))
        if self._tx:
            self._queue(data)
            return
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail(PortClosed(f"write failed: {exc}"))
            raise PortClosed(str(exc)) from exc
        self.bytes_written += n
        if n < len(data):
            self._queue(data[n:])

    def _queue(self, data: bytes) -> None:
        room = self.max_pending - len(self._tx)
        if room < len(data):
            self.bytes_dropped += len(data) - max(room, 0)
            data = data[: max(room, 0)]
        self._tx += data
        if self._tx and not self._writing:
            self._loop.add_writer(self.fd, self._on_writable)
            self._writing = True

    def _on_writable(self) -> None:
        try:
            n = os.write(self.fd, self._tx)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(PortClosed(f"write failed: {exc}"))
            return
        self.bytes_written += n
        del self._tx[:n]
        if not self._tx:
            self._loop.remove_writer(self.fd)
            self._writing = False

    def close(self) -> None:
        self._fail(PortClosed("closed"))


class SerialPort:
    """A serial device opened 8N1 raw, read and written through :class:`FdStream`."""

    def __init__(self, ser: serial.Serial) -> None:
        self._ser = ser
        self.path = str(ser.port)
        self.stream = FdStream(ser.fd)

    @classmethod
    def open(cls, path: str, baud: int) -> SerialPort:
        """Open and configure ``path``; raises OSError (or serial.SerialException) if absent.

        Stale input left in the kernel buffer from before we opened is discarded.
        """
        ser = serial.Serial()
        ser.port = path
        ser.baudrate = baud
        ser.timeout = 0
        ser.write_timeout = 0
        ser.exclusive = True  # flock: a second daemon on the same device fails to open
        ser.open()
        try:
            ser.reset_input_buffer()
            return cls(ser)
        except BaseException:
            ser.close()
            raise

    @property
    def fd(self) -> int:
        return int(self._ser.fd)

    async def read(self) -> bytes:
        return await self.stream.read()

    def read_available(self) -> bytes:
        return self.stream.read_available()

    def write(self, data: bytes) -> None:
        self.stream.write(data)

    def set_dtr(self, level: bool) -> bool:
        """Drive DTR; False if the port has no modem lines (a pty), which is tolerated."""
        try:
            self._ser.dtr = level
        except OSError as exc:
            if exc.errno in MODEM_LINE_UNSUPPORTED:
                return False
            raise
        return True

    def close(self) -> None:
        self.stream.close()
        with contextlib.suppress(OSError):  # a vanished device: nothing left to release
            self._ser.close()


class Backoff:
    """Exponential delays between reconnection attempts; reset after a good session.

    ``tick``, if given, is called at least every ``TICK_S`` while waiting: a driver whose
    loop must show it is alive (``ctx.beat``) is alive while it waits to reopen.
    """

    TICK_S = 0.25

    def __init__(
        self, initial_s: float, maximum_s: float, tick: Callable[[], None] | None = None
    ) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self.attempt = 0
        self.tick = tick

    def reset(self) -> None:
        self.attempt = 0

    async def wait(self) -> None:
        loop = asyncio.get_running_loop()
        until = loop.time() + backoff_s(self.attempt, self.initial_s, self.maximum_s)
        self.attempt += 1
        while (left := until - loop.time()) > 0:
            if self.tick is None:
                await asyncio.sleep(left)
                return
            self.tick()
            await asyncio.sleep(min(left, self.TICK_S))


async def open_when_present(
    path: str,
    baud: int,
    backoff: Backoff,
    on_missing: Callable[[OSError], None] | None = None,
) -> SerialPort:
    """Open the port, waiting with backoff while it cannot be opened (unplugged, not yet
    enumerated); ``on_missing`` hears about it once, so the log says what is missing
    without repeating itself."""
    while True:
        try:
            return SerialPort.open(path, baud)
        except OSError as exc:
            if on_missing is not None:
                on_missing(exc)
                on_missing = None
            await backoff.wait()
