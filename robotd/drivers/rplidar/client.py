"""The RPLidar over one open serial port: requests, the sample stream and the motor."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

from robotd.drivers.rplidar.protocol import (
    ACC_BOARD_DESCRIPTOR,
    DESCRIPTOR_LEN,
    EXPRESS_DESCRIPTOR,
    HEALTH_DESCRIPTOR,
    INFO_DESCRIPTOR,
    SAMPLERATE_DESCRIPTOR,
    SCAN_DESCRIPTOR,
    Cmd,
    Descriptor,
    DeviceInfo,
    Health,
    SampleRate,
    decode_acc_board_flag,
    encode_motor_pwm,
    encode_request,
    find_descriptor,
)
from robotd.drivers.serial import LinkStalled, SerialPort


class LidarError(Exception):
    """The lidar answered, but not usably (a protection stop that RESET does not clear)."""


@dataclass
class RplidarStats:
    """Counters of one plugin instance (the corruption tests and operators read these)."""

    bytes_in: int = 0
    samples: int = 0
    bytes_skipped: int = 0
    descriptor_bytes_skipped: int = 0
    revolutions: int = 0
    revolutions_dropped: int = 0
    samples_out_of_sequence: int = 0
    """Marked invalid: angle far from both neighbours (bogus samples after a resync)."""
    sample_timeouts: int = 0
    health_checks: int = 0
    resets: int = 0
    connects: int = 0
    link_errors: int = 0


class RplidarClient:
    """Requests and the sample stream over one open port; no retry policy of its own."""

    def __init__(self, port: SerialPort, stats: RplidarStats, timeout_s: float = 1.0) -> None:
        self.port = port
        self.stats = stats
        self.timeout_s = timeout_s
        self.rx = bytearray()
        """Bytes received but not yet consumed (samples after a SCAN descriptor)."""

    async def _fill(self) -> None:
        data = await self.port.read()
        self.stats.bytes_in += len(data)
        self.rx += data

    async def request(self, cmd: int, payload: bytes, expected: Descriptor) -> bytes:
        """Send a request, hunt for its descriptor and return a single-mode payload (or,
        for multi mode, leave the data in ``rx``). LinkStalled if nothing comes in time."""
        self.rx.clear()
        self.port.stream.discard_input()
        self.port.write(encode_request(cmd, payload))
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    at, drop = find_descriptor(self.rx, expected)
                    if drop:
                        self.stats.descriptor_bytes_skipped += drop
                        del self.rx[:drop]
                        at -= drop if at >= 0 else 0
                    if at >= 0:
                        end = DESCRIPTOR_LEN + (expected.size if expected.mode == 0 else 0)
                        if len(self.rx) >= end:
                            payload_out = bytes(self.rx[DESCRIPTOR_LEN:end])
                            del self.rx[:end]
                            return payload_out
                    await self._fill()
        except TimeoutError:
            raise LinkStalled(f"no answer to command 0x{cmd:02X}") from None

    async def get_info(self) -> DeviceInfo:
        return DeviceInfo.decode(await self.request(Cmd.GET_INFO, b"", INFO_DESCRIPTOR))

    async def get_health(self) -> Health:
        self.stats.health_checks += 1
        return Health.decode(await self.request(Cmd.GET_HEALTH, b"", HEALTH_DESCRIPTOR))

    async def get_samplerate(self) -> SampleRate:
        raw = await self.request(Cmd.GET_SAMPLERATE, b"", SAMPLERATE_DESCRIPTOR)
        return SampleRate.decode(raw)

    async def get_acc_board_flag(self) -> int:
        raw = await self.request(Cmd.GET_ACC_BOARD_FLAG, bytes(4), ACC_BOARD_DESCRIPTOR)
        return decode_acc_board_flag(raw)

    async def stop(self) -> None:
        """STOP, then the ≥1 ms the device needs before the next request (§1.3)."""
        self.port.write(encode_request(Cmd.STOP))
        await asyncio.sleep(0.002)
        self.port.stream.discard_input()
        self.rx.clear()

    async def reset(self, quiet_s: float = 0.05, max_s: float = 2.0) -> int:
        """RESET, then swallow the text banner: read until the line has been quiet for
        ``quiet_s`` (2 ms is not enough on a real A1, §1.10). Returns the bytes dropped."""
        self.stats.resets += 1
        self.port.write(encode_request(Cmd.RESET))
        dropped = 0
        deadline = time.monotonic() + max_s
        while time.monotonic() < deadline:
            try:
                async with asyncio.timeout(quiet_s):
                    dropped += len(await self.port.read())
            except TimeoutError:
                break
        self.rx.clear()
        return dropped

    async def start_scan(self, express: bool = False) -> None:
        if express:
            await self.request(Cmd.EXPRESS_SCAN, bytes(5), EXPRESS_DESCRIPTOR)
        else:
            await self.request(Cmd.SCAN, b"", SCAN_DESCRIPTOR)

    async def read_stream(self) -> bytes:
        """Sample bytes: first what followed the descriptor, then whatever arrives."""
        if not self.rx:
            await self._fill()
        data = bytes(self.rx)
        self.rx.clear()
        return data


class Motor:
    """Spins the lidar: PWM on an accessory board (A2/A3), else the adapter's DTR (A1).

    pyserial asserts DTR on open, which stops an A1; ``DTR=False`` starts it (§1.10).
    """

    def __init__(self, port: SerialPort, pwm_capable: bool, pwm: int) -> None:
        self.port = port
        self.pwm_capable = pwm_capable
        self.pwm = pwm
        self.dtr_supported = True

    def start(self) -> None:
        if self.pwm_capable:
            self.port.write(encode_motor_pwm(self.pwm))
        else:
            self.dtr_supported = self.port.set_dtr(False)

    def stop(self) -> None:
        if self.pwm_capable:
            self.port.write(encode_motor_pwm(0))
        else:
            self.dtr_supported = self.port.set_dtr(True)
