"""A byte-exact Kobuki on the master side of a pty (docs/protocols.md §2).

Streams feedback at 50 Hz from the moment it serves (the base talks unasked): Basic Sensor
Data (0x01) and Inertia (0x04) in every packet, plus hardware/firmware version and UDID in
the packet after a Request Extra asked for them. Base Control commands become wheel
speeds by the inverse of kobuki_core's mapping and go to the source; like the firmware, the
emulator holds the last command until told otherwise (§2.9).

    emu = KobukiEmulator(source)
    await emu.serve(port)        # until cancelled
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from robotd.drivers.kobuki.protocol import (
    BaseControl,
    CoreSensors,
    Extra,
    FeedbackPacket,
    Inertia,
    PacketFinder,
    RequestExtra,
    SoundSequence,
    Version,
    base_control_to_wheels,
    decode_commands,
    encode_packet,
)
from robotd.sim.notify import Changes
from robotd.sim.pty import PtyPort
from robotd.sim.sources import BaseSource

FEEDBACK_HZ = 50.0
MM_S_PER_PWM = 6.0
"""A rough PWM duty for the reported wheel speed (the driver does not use it)."""


HARDWARE = Version(1, 0, 4)
FIRMWARE = Version(1, 2, 0)
"""kobuki_core's recommended 0x010200 (§2.3)."""


def _int16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


class KobukiEmulator:
    def __init__(
        self,
        source: BaseSource,
        hardware: Version = HARDWARE,
        firmware: Version = FIRMWARE,
        udid: tuple[int, int, int] = (0x4B4F4255, 0x4B492D45, 0x4D550001),
        battery_dv: int = 162,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.source = source
        self.hardware = hardware
        self.firmware = firmware
        self.udid = udid
        self.battery_dv = battery_dv
        self.clock = clock
        self.finder = PacketFinder()
        self.base_control: BaseControl = BaseControl(0, 0)
        self.base_controls = 0
        self.sounds: list[int] = []
        self.extra_requests = 0
        self.packets_sent = 0
        self._extra = 0
        self._wheels = (0.0, 0.0)
        self._t0 = clock()
        self.changes = Changes()
        """Notified after every command packet received and every feedback packet sent."""
        self._silent = asyncio.Event()
        self._silent.set()

    def freeze(self) -> None:
        """Stop talking (a hung firmware) until :meth:`thaw`; commands are still obeyed."""
        self._silent.clear()

    def thaw(self) -> None:
        self._silent.set()

    async def serve(self, port: PtyPort) -> None:
        feedback = asyncio.create_task(self._feedback(port), name="kobuki-emu-feedback")
        try:
            while True:
                data = await port.read()
                for payload in self.finder.feed(data):
                    self._handle(payload)
                self.changes.notify()
        finally:
            feedback.cancel()

    def _handle(self, payload: bytes) -> None:
        now = self.clock()
        for cmd in decode_commands(payload):
            if isinstance(cmd, BaseControl):
                self.base_control = cmd
                self.base_controls += 1
                left, right = base_control_to_wheels(cmd)
                self._wheels = (left, right)
                self.source.command(now, left, right)
            elif isinstance(cmd, SoundSequence):
                self.sounds.append(cmd.sequence)
            elif isinstance(cmd, RequestExtra):
                self.extra_requests += 1
                self._extra |= cmd.flags

    def packet(self, t: float) -> bytes:
        """The feedback packet at time ``t`` (and the extras asked for since the last)."""
        fb = self.source.feedback(t)
        left, right = self._wheels
        core = CoreSensors(
            timestamp_ms=round((t - self._t0) * 1000.0) & 0xFFFF,
            bumper=fb.bumper,
            wheel_drop=fb.wheel_drop,
            cliff=fb.cliff,
            left_encoder=fb.left_ticks & 0xFFFF,
            right_encoder=fb.right_ticks & 0xFFFF,
            left_pwm=max(-127, min(127, int(left / MM_S_PER_PWM))),
            right_pwm=max(-127, min(127, int(right / MM_S_PER_PWM))),
            battery_dv=self.battery_dv,
        )
        heading_deg = (math.degrees(fb.heading_rad) + 180.0) % 360.0 - 180.0
        inertia = Inertia(
            _int16(heading_deg * 100.0),
            _int16(math.degrees(fb.rate_rad_s) * 100.0),
        )
        extra, self._extra = self._extra, 0
        packet = FeedbackPacket(
            core=core,
            inertia=inertia,
            hardware=self.hardware if extra & Extra.HARDWARE_VERSION else None,
            firmware=self.firmware if extra & Extra.FIRMWARE_VERSION else None,
            udid=self.udid if extra & Extra.UDID else None,
        )
        return encode_packet(packet.encode())

    async def _feedback(self, port: PtyPort) -> None:
        period = 1.0 / FEEDBACK_HZ
        deadline = self.clock()
        while True:
            deadline += period
            delay = deadline - self.clock()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                deadline = self.clock()  # fell behind: do not burst to catch up
            if not self._silent.is_set():
                continue
            if port.write(self.packet(self.clock())):
                self.packets_sent += 1
                self.changes.notify()
