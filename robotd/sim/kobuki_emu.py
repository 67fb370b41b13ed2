"""A byte-exact Kobuki on the master side of a pty (docs/protocols.md §2).

Streams feedback at 50 Hz from the moment it serves (the base talks unasked): Basic Sensor
Data (0x01) and Inertia (0x04) in every packet, and (``optional``, on by default, as a real
base does) docking IR, cliff ADC, motor current, raw 3-axis gyro and GP input; hardware and
firmware version and UDID in the packet after a Request Extra asked for them. Base Control
commands become wheel speeds by the inverse of kobuki_core's mapping and go to the source;
like the firmware, the emulator holds the last command until told otherwise (§2.9), also
while its port is unplugged (the base runs on its battery; only the USB link is gone).

Faults: :meth:`freeze` (a hung firmware: silent, still obeying), :meth:`power_cycle` (the
base switched off for a while: silent and stopped, then its clock, encoders and gyro start
again from zero). Unplugging and line noise are the port's (:class:`~robotd.sim.pty.PtyPort`).

    emu = KobukiEmulator(source)
    await emu.serve(port)        # until cancelled
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from robotd.drivers.kobuki.protocol import (
    FEEDBACK_HZ,
    BaseControl,
    CliffADC,
    CoreSensors,
    DockIR,
    Extra,
    FeedbackPacket,
    GpInput,
    Inertia,
    MotorCurrent,
    OptionalSubPayload,
    PacketFinder,
    RawGyro,
    RequestExtra,
    SoundSequence,
    Version,
    base_control_to_wheels,
    decode_commands,
    encode_packet,
)
from robotd.sim.notify import Changes
from robotd.sim.pty import PtyPort
from robotd.sim.sources import BaseFeedback, BaseSource

MM_S_PER_PWM = 6.0
"""A rough PWM duty for the reported wheel speed (the driver does not use it)."""
MA10_PER_MM_S = 0.2
"""A rough motor current (10 mA units) per mm/s of wheel speed, for the 0x06 sub-payload."""
GYRO_DPS_PER_DIGIT = 0.00875
"""The raw gyro's scale (an L3G4200D at ±250 °/s)."""
CLIFF_FLOOR_ADC = 1800
"""The cliff PSDs' reading over a floor."""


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
        optional: bool = True,
    ) -> None:
        self.source = source
        self.hardware = hardware
        self.firmware = firmware
        self.udid = udid
        self.battery_dv = battery_dv
        self.clock = clock
        self.optional = optional
        """Send the optional per-packet sub-payloads (0x03, 0x05, 0x06, 0x0D, 0x10)."""
        self.finder = PacketFinder()
        self.base_control: BaseControl = BaseControl(0, 0)
        self.base_controls = 0
        self.sounds: list[int] = []
        self.extra_requests = 0
        self.packets_sent = 0
        self.power_cycles = 0
        self._extra = 0
        self._wheels = (0.0, 0.0)
        self._t0 = clock()
        self._zero = (0, 0, 0.0)
        """Source ticks (left, right) and heading at power-up: the counters start there."""
        self._off_until = -math.inf
        self.changes = Changes()
        """Notified after every command packet received and every feedback packet sent."""
        self._silent = asyncio.Event()
        self._silent.set()

    def freeze(self) -> None:
        """Stop talking (a hung firmware) until :meth:`thaw`; commands are still obeyed."""
        self._silent.clear()

    def thaw(self) -> None:
        self._silent.set()

    def power_cycle(self, off_s: float) -> None:
        """Switch the base off for ``off_s`` seconds: it stops, says nothing and hears
        nothing; then it boots with its clock, encoders and gyro angle at zero."""
        now = self.clock()
        self._off_until = now + off_s
        self._command(now, BaseControl(0, 0))
        self._extra = 0
        self.power_cycles += 1

    @property
    def powered(self) -> bool:
        return self.clock() >= self._off_until

    def _boot_if_due(self, t: float) -> None:
        if self._off_until > -math.inf and t >= self._off_until:
            self._off_until = -math.inf
            fb = self.source.feedback(t)
            self._zero = (fb.left_ticks, fb.right_ticks, fb.heading_rad)
            self._t0 = t

    async def serve(self, port: PtyPort) -> None:
        feedback = asyncio.create_task(self._feedback(port), name="kobuki-emu-feedback")
        try:
            while True:
                data = await port.read()
                payloads = self.finder.feed(data)
                if self.powered:
                    for payload in payloads:
                        self._handle(payload)
                self.changes.notify()
        finally:
            feedback.cancel()

    def _command(self, now: float, cmd: BaseControl) -> None:
        self.base_control = cmd
        left, right = base_control_to_wheels(cmd)
        self._wheels = (left, right)
        self.source.command(now, left, right)

    def _handle(self, payload: bytes) -> None:
        now = self.clock()
        for cmd in decode_commands(payload):
            if isinstance(cmd, BaseControl):
                self.base_controls += 1
                self._command(now, cmd)
            elif isinstance(cmd, SoundSequence):
                self.sounds.append(cmd.sequence)
            elif isinstance(cmd, RequestExtra):
                self.extra_requests += 1
                self._extra |= cmd.flags

    def packet(self, t: float) -> bytes:
        """The feedback packet at time ``t`` (and the extras asked for since the last)."""
        self._boot_if_due(t)
        fb = self.source.feedback(t)
        left, right = self._wheels
        zero_left, zero_right, zero_heading = self._zero
        core = CoreSensors(
            timestamp_ms=round((t - self._t0) * 1000.0) & 0xFFFF,
            bumper=fb.bumper,
            wheel_drop=fb.wheel_drop,
            cliff=fb.cliff,
            left_encoder=(fb.left_ticks - zero_left) & 0xFFFF,
            right_encoder=(fb.right_ticks - zero_right) & 0xFFFF,
            left_pwm=max(-127, min(127, int(left / MM_S_PER_PWM))),
            right_pwm=max(-127, min(127, int(right / MM_S_PER_PWM))),
            battery_dv=self.battery_dv,
        )
        heading_deg = (math.degrees(fb.heading_rad - zero_heading) + 180.0) % 360.0 - 180.0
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
            optional=self._optional(fb) if self.optional else (),
        )
        return encode_packet(packet.encode())

    def _optional(self, fb: BaseFeedback) -> tuple[OptionalSubPayload, ...]:
        """What a real base adds to every packet: no dock in sight, a floor under every
        cliff sensor, currents that follow the wheel speeds, 2 or 3 raw gyro readings."""
        left, right = self._wheels
        floor = 0 if fb.cliff else CLIFF_FLOOR_ADC
        z = _int16(math.degrees(fb.rate_rad_s) / GYRO_DPS_PER_DIGIT)
        frame = self.packets_sent & 0xFF
        return (
            DockIR(),
            CliffADC(floor, floor, floor),
            MotorCurrent(
                min(255, round(abs(left) * MA10_PER_MM_S)),
                min(255, round(abs(right) * MA10_PER_MM_S)),
            ),
            RawGyro(frame, ((0, 0, z),) * (2 + frame % 2)),
            GpInput(),
        )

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
            if not self._silent.is_set() or not self.powered:
                continue
            if port.write(self.packet(self.clock())):
                self.packets_sent += 1
                self.changes.notify()
