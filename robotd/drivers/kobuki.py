"""Yujin Kobuki base: the protocol codec, odometry, and the ``kobuki`` plugin.

Byte layouts and test vectors are in docs/protocols.md §2. Framing is ``AA 55 LEN PAYLOAD
CS`` both ways; the payload is a list of (ID, SUBLEN, DATA) sub-payloads. The codec and the
odometry are pure. The plugin mirrors kobuki_core's loop: every 50 Hz feedback packet
updates odometry and the bumpers, and is answered with the current Base Control command;
nothing is sent while the link is not alive. On top of that sits the deadman of
kobuki_node (``cmd_vel_timeout`` 0.6 s): the base gets a stop when the velocity mux fell
silent, because the firmware itself holds the last command forever (§2.9).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
import os
import struct
import time
from dataclasses import dataclass, field

import numpy as np
import serial

from robotd.aio import cancel_and_wait
from robotd.config import BaseConfig, RobotConfig
from robotd.drivers.serial import Backoff, LinkStalled, PortClosed, SerialPort, open_when_present
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    ODOM,
    Bumper,
    BumperBits,
    CliffBits,
    Odometry,
    VelocityCommand,
    WheelDropBits,
)
from robotd.plugins import Plugin, PluginContext

STX = b"\xaa\x55"
MIN_LEN = 3
"""Smallest payload: one sub-payload with one data byte (§2.2)."""

WHEEL_BASE_M = 0.230
WHEEL_RADIUS_M = 0.035
TICK_TO_RAD = float(np.float32(0.002436916871363930187454))
"""kobuki_core writes it as a float literal, so it is float32 (§2.7)."""
COMPATIBLE_FIRMWARE_MAJOR = 1


class Feedback(enum.IntEnum):
    CORE_SENSORS = 0x01
    INERTIA = 0x04
    HARDWARE_VERSION = 0x0A
    FIRMWARE_VERSION = 0x0B
    UDID = 0x13


class Command(enum.IntEnum):
    BASE_CONTROL = 0x01
    SOUND_SEQUENCE = 0x04
    REQUEST_EXTRA = 0x09


class Extra(enum.IntFlag):
    HARDWARE_VERSION = 0x01
    FIRMWARE_VERSION = 0x02
    UDID = 0x08


class Sound(enum.IntEnum):
    ON = 0
    OFF = 1
    RECHARGE = 2
    BUTTON = 3
    ERROR = 4
    CLEANING_START = 5
    CLEANING_END = 6


# --------------------------------------------------------------------------- framing


def xor(data: bytes | bytearray) -> int:
    out = 0
    for b in data:
        out ^= b
    return out


def encode_packet(payload: bytes) -> bytes:
    """``AA 55 LEN PAYLOAD CS`` with CS = XOR of LEN and the payload (§2.2)."""
    if not MIN_LEN <= len(payload) <= 255:
        raise ValueError(f"payload length {len(payload)} outside {MIN_LEN}..255")
    body = bytes((len(payload),)) + payload
    return STX + body + bytes((xor(body),))


def sub_payload(ident: int, data: bytes) -> bytes:
    return bytes((ident, len(data))) + data


@dataclass
class PacketFinder:
    """kobuki_core's packet finder (§2.2): hunt AA 55, take LEN and LEN+1 more bytes, check
    the XOR.

    kobuki_core drops a failed candidate whole and hunts on after it, so a packet whose LEN
    was damaged (or that was truncated) takes the packets its LEN covers along with it, up
    to 256 bytes. With ``rescan`` (the default) the hunt resumes just after the failed
    candidate's AA instead, which finds those packets again: only damaged packets are lost.
    ``rescan=False`` is kobuki_core's behaviour exactly.
    """

    rescan: bool = True
    packets: int = 0
    bad_checksum: int = 0
    bad_length: int = 0
    bytes_skipped: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        buf = self._buf
        out: list[bytes] = []
        pos = 0
        while True:
            i = buf.find(STX, pos)
            if i < 0:
                keep = len(buf) - 1 if len(buf) > pos and buf[-1] == STX[0] else len(buf)
                self.bytes_skipped += keep - pos
                pos = keep
                break
            self.bytes_skipped += i - pos
            pos = i
            if len(buf) - pos < 3:
                break
            n = buf[pos + 2]
            if n < MIN_LEN:
                self.bad_length += 1
                self.bytes_skipped += 3
                pos += 3
                continue
            end = pos + 3 + n + 1
            if end > len(buf):
                break
            if xor(buf[pos + 2 : end]):
                self.bad_checksum += 1
                skip = 1 if self.rescan else end - pos
                self.bytes_skipped += skip
                pos += skip
                continue
            out.append(bytes(buf[pos + 3 : end - 1]))
            self.packets += 1
            pos = end
        del buf[:pos]
        return out


def split_sub_payloads(payload: bytes) -> tuple[list[tuple[int, bytes]], int]:
    """(ID, DATA) pairs in order, and how many bytes at the end could not be parsed: as in
    kobuki_core, a tail under 3 bytes or a SUBLEN running past the payload ends the walk."""
    out: list[tuple[int, bytes]] = []
    pos = 0
    while len(payload) - pos >= 3:
        ident, n = payload[pos], payload[pos + 1]
        if pos + 2 + n > len(payload):
            break
        out.append((ident, payload[pos + 2 : pos + 2 + n]))
        pos += 2 + n
    return out, len(payload) - pos


# --------------------------------------------------------------------------- feedback


@dataclass(frozen=True, slots=True)
class CoreSensors:
    """Basic Sensor Data, ID 0x01, 15 bytes (§2.4)."""

    timestamp_ms: int
    bumper: int
    wheel_drop: int
    cliff: int
    left_encoder: int
    right_encoder: int
    left_pwm: int = 0
    right_pwm: int = 0
    buttons: int = 0
    charger: int = 0
    battery_dv: int = 0
    """Battery voltage in 0.1 V."""
    over_current: int = 0

    FORMAT = "<HBBBHHbbBBBB"

    def encode(self) -> bytes:
        return sub_payload(
            Feedback.CORE_SENSORS,
            struct.pack(
                self.FORMAT,
                self.timestamp_ms & 0xFFFF,
                self.bumper,
                self.wheel_drop,
                self.cliff,
                self.left_encoder & 0xFFFF,
                self.right_encoder & 0xFFFF,
                self.left_pwm,
                self.right_pwm,
                self.buttons,
                self.charger,
                self.battery_dv,
                self.over_current,
            ),
        )

    @classmethod
    def decode(cls, data: bytes) -> CoreSensors:
        return cls(*struct.unpack(cls.FORMAT, data))


@dataclass(frozen=True, slots=True)
class Inertia:
    """Inertial sensor, ID 0x04, 7 bytes: angle and rate in hundredths of a degree (§2.5)."""

    angle_cdeg: int
    rate_cdeg_s: int

    def encode(self) -> bytes:
        return sub_payload(
            Feedback.INERTIA, struct.pack("<hh", self.angle_cdeg, self.rate_cdeg_s) + bytes(3)
        )

    @classmethod
    def decode(cls, data: bytes) -> Inertia:
        angle, rate = struct.unpack_from("<hh", data)
        return cls(angle, rate)

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_cdeg / 100.0)

    @property
    def rate_rad_s(self) -> float:
        return math.radians(self.rate_cdeg_s / 100.0)


@dataclass(frozen=True, slots=True)
class Version:
    """Hardware/firmware version (IDs 0x0A/0x0B): patch, minor, major (+ a zero byte)."""

    major: int
    minor: int
    patch: int

    def encode(self, ident: int) -> bytes:
        return sub_payload(ident, bytes((self.patch, self.minor, self.major, 0)))

    @classmethod
    def decode(cls, data: bytes) -> Version:
        # Old firmware sends 2 bytes (patch, minor) and no major (§2.3).
        patch, minor = data[0], data[1]
        major = data[2] if len(data) >= 3 else 0
        return cls(major, minor, patch)

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch}"


@dataclass(frozen=True, slots=True)
class FeedbackPacket:
    """What one feedback packet carried; absent sub-payloads are None."""

    core: CoreSensors | None = None
    inertia: Inertia | None = None
    hardware: Version | None = None
    firmware: Version | None = None
    udid: tuple[int, int, int] | None = None
    malformed: int = 0
    """Sub-payloads skipped: a known ID with the wrong SUBLEN, or a truncated tail."""

    def encode(self) -> bytes:
        """The payload (no framing) in the order the base sends it."""
        parts = []
        if self.core is not None:
            parts.append(self.core.encode())
        if self.inertia is not None:
            parts.append(self.inertia.encode())
        if self.hardware is not None:
            parts.append(self.hardware.encode(Feedback.HARDWARE_VERSION))
        if self.firmware is not None:
            parts.append(self.firmware.encode(Feedback.FIRMWARE_VERSION))
        if self.udid is not None:
            parts.append(sub_payload(Feedback.UDID, struct.pack("<III", *self.udid)))
        return b"".join(parts)


def decode_feedback(payload: bytes) -> FeedbackPacket:
    """Parse the sub-payloads we use; unknown IDs are skipped by their SUBLEN (§2.2)."""
    core = inertia = hardware = firmware = udid = None
    pieces, leftover = split_sub_payloads(payload)
    malformed = 1 if leftover else 0
    for ident, data in pieces:
        n = len(data)
        if ident == Feedback.CORE_SENSORS and n == 15:
            core = CoreSensors.decode(data)
        elif ident == Feedback.INERTIA and n == 7:
            inertia = Inertia.decode(data)
        elif ident == Feedback.HARDWARE_VERSION and n in (2, 4):
            hardware = Version.decode(data)
        elif ident == Feedback.FIRMWARE_VERSION and n in (2, 4):
            firmware = Version.decode(data)
        elif ident == Feedback.UDID and n == 12:
            a, b, c = struct.unpack("<III", data)
            udid = (a, b, c)
        elif ident in Feedback._value2member_map_:
            malformed += 1
    return FeedbackPacket(core, inertia, hardware, firmware, udid, malformed)


# --------------------------------------------------------------------------- commands


def encode_base_control(speed_mm_s: int, radius_mm: int) -> bytes:
    return encode_packet(
        sub_payload(Command.BASE_CONTROL, struct.pack("<hh", speed_mm_s, radius_mm))
    )


STOP_FRAME = encode_base_control(0, 0)


def encode_sound_sequence(sequence: int) -> bytes:
    return encode_packet(sub_payload(Command.SOUND_SEQUENCE, bytes((sequence,))))


def encode_request_extra(flags: int) -> bytes:
    return encode_packet(sub_payload(Command.REQUEST_EXTRA, struct.pack("<H", flags)))


@dataclass(frozen=True, slots=True)
class BaseControl:
    speed_mm_s: int
    radius_mm: int


@dataclass(frozen=True, slots=True)
class SoundSequence:
    sequence: int


@dataclass(frozen=True, slots=True)
class RequestExtra:
    flags: int


@dataclass(frozen=True, slots=True)
class OtherCommand:
    ident: int
    data: bytes


AnyCommand = BaseControl | SoundSequence | RequestExtra | OtherCommand


def decode_commands(payload: bytes) -> list[AnyCommand]:
    """Host→base sub-payloads, as the firmware (our emulator) reads them."""
    out: list[AnyCommand] = []
    for ident, data in split_sub_payloads(payload)[0]:
        if ident == Command.BASE_CONTROL and len(data) == 4:
            speed, radius = struct.unpack("<hh", data)
            out.append(BaseControl(speed, radius))
        elif ident == Command.SOUND_SEQUENCE and len(data) == 1:
            out.append(SoundSequence(data[0]))
        elif ident == Command.REQUEST_EXTRA and len(data) == 2:
            out.append(RequestExtra(struct.unpack("<H", data)[0]))
        else:
            out.append(OtherCommand(ident, bytes(data)))
    return out


def _to_int16(x: float) -> int:
    """Clamp to int16, then truncate toward zero (kobuki_core's conversion)."""
    return int(max(-32768.0, min(32767.0, x)))


def velocity_to_base_control(
    v: float, omega: float, wheel_base_m: float = WHEEL_BASE_M
) -> BaseControl:
    """kobuki_core's (speed, radius) from body velocities (§2.6): the speed of the outer
    wheel in mm/s and the turn radius in mm (0 straight, 1 spin in place)."""
    b_mm = 1000.0 * wheel_base_m
    if abs(omega) < 1e-4:
        return BaseControl(_to_int16(1000.0 * v), 0)
    radius = 1000.0 * v / omega
    if abs(v) < 1e-4 or abs(radius) <= 1.0:
        return BaseControl(_to_int16(b_mm * omega / 2.0), 1)
    speed = (radius + b_mm / 2.0) * omega if radius > 0 else (radius - b_mm / 2.0) * omega
    return BaseControl(_to_int16(speed), _to_int16(radius))


def base_control_to_wheels(
    cmd: BaseControl, wheel_base_m: float = WHEEL_BASE_M
) -> tuple[float, float]:
    """(left, right) wheel speeds in mm/s: the inverse of :func:`velocity_to_base_control`,
    as the firmware applies it (§2.6, derived)."""
    speed, radius = float(cmd.speed_mm_s), float(cmd.radius_mm)
    half = 500.0 * wheel_base_m
    if cmd.radius_mm == 0:
        return speed, speed
    if cmd.radius_mm == 1:
        return -speed, speed
    omega = speed / (radius + half) if radius > 0 else speed / (radius - half)
    return omega * (radius - half), omega * (radius + half)


# --------------------------------------------------------------------------- odometry


@dataclass
class DiffDriveOdometry:
    """kobuki_core's dead reckoning (§2.8): wheel increments from 16-bit encoder deltas,
    an Euler step with the heading before the step, and (kobuki_node's default) the
    heading replaced by the gyro's, zeroed at its first reading."""

    wheel_base_m: float = WHEEL_BASE_M
    wheel_radius_m: float = WHEEL_RADIUS_M
    use_gyro_heading: bool = True
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    _last: tuple[int, int, int] | None = None
    _gyro_offset: float | None = None

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    def rebase(self) -> None:
        """Forget the encoder and gyro baselines (after a reconnect: the base may have
        rebooted); the pose carries on from where it was."""
        self._last = None
        self._gyro_offset = None

    def update(self, core: CoreSensors, inertia: Inertia | None) -> bool:
        """Advance by one feedback packet; False for the first packet (baseline only)."""
        gyro = None
        if self.use_gyro_heading and inertia is not None:
            if self._gyro_offset is None:
                self._gyro_offset = inertia.angle_rad - self.theta
            gyro = wrap_angle(inertia.angle_rad - self._gyro_offset)
        last = self._last
        self._last = (core.left_encoder, core.right_encoder, core.timestamp_ms)
        if last is None:
            return False
        d_left = _delta16(core.left_encoder, last[0]) * TICK_TO_RAD
        d_right = _delta16(core.right_encoder, last[1]) * TICK_TO_RAD
        dt = _delta16(core.timestamp_ms, last[2]) / 1000.0
        ds = self.wheel_radius_m * (d_left + d_right) / 2.0
        d_theta = self.wheel_radius_m * (d_right - d_left) / self.wheel_base_m
        self.x += ds * math.cos(self.theta)
        self.y += ds * math.sin(self.theta)
        if gyro is not None:
            assert inertia is not None
            self.theta = gyro
            omega = inertia.rate_rad_s
        else:
            self.theta = wrap_angle(self.theta + d_theta)
            omega = d_theta / dt if dt > 0 else self.omega
        if dt > 0:
            self.v = ds / dt
            self.omega = omega
        return True


def _delta16(now: int, last: int) -> int:
    """Signed difference of two u16 counters (the wrap at 65536)."""
    d = (now - last) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


# --------------------------------------------------------------------------- plugin


@dataclass
class KobukiStats:
    packets: int = 0
    bad_checksum: int = 0
    bad_length: int = 0
    bytes_skipped: int = 0
    malformed_sub_payloads: int = 0
    commands_sent: int = 0
    deadman_stops: int = 0
    link_timeouts: int = 0
    connects: int = 0
    link_errors: int = 0


class KobukiPlugin(Plugin):
    """Odometry and bumpers from the base; BASE_CMD velocities to it."""

    name = "kobuki"
    devices = ("base",)
    shutdown_stage = 1

    BACKOFF_MIN_S = 0.05
    EXTRA_EVERY = 10
    """Re-ask for versions/UDID every this many packets until they came (kobuki_core)."""

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg: BaseConfig = robot.devices.base
        self.stats = KobukiStats()
        self.odometry = DiffDriveOdometry(use_gyro_heading=self.cfg.use_gyro_heading)
        self.hardware: Version | None = None
        self.firmware: Version | None = None
        self.udid: tuple[int, int, int] | None = None
        self.alive = False
        self._command = VelocityCommand.stop(0.0)
        self._command_at = -math.inf
        self._port: SerialPort | None = None
        self._deadman_tripped = True

    # -- commands ---------------------------------------------------------------------

    def target(self, now: float) -> BaseControl:
        """What the base should do now: the last command within the base's limits, or a
        stop once it is older than deadman_s."""
        if now - self._command_at > self.cfg.deadman_s:
            if not self._deadman_tripped:
                self._deadman_tripped = True
                self.stats.deadman_stops += 1
            return BaseControl(0, 0)
        cmd = self._command
        if not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
            return BaseControl(0, 0)  # min/max would pass a NaN through as full speed
        v = max(-self.cfg.max_v, min(self.cfg.max_v, cmd.v))
        omega = max(-self.cfg.max_omega, min(self.cfg.max_omega, cmd.omega))
        return velocity_to_base_control(v, omega)

    def _send_target(self, port: SerialPort) -> None:
        target = self.target(time.monotonic())
        port.write(encode_base_control(target.speed_mm_s, target.radius_mm))
        self.stats.commands_sent += 1

    async def _follow_commands(self, ctx: PluginContext) -> None:
        with ctx.bus.subscribe(BASE_CMD, mode="latest", name="kobuki") as sub:
            async for cmd in sub:
                if not (math.isfinite(cmd.v) and math.isfinite(cmd.omega)):
                    ctx.log.error("non-finite velocity command; stopping", v=cmd.v, omega=cmd.omega)
                self._command = cmd
                self._command_at = time.monotonic()
                self._deadman_tripped = False
                port = self._port
                if self.alive and port is not None and not port.stream.closed:
                    # Do not wait up to 20 ms for the next feedback packet (a stop matters).
                    with contextlib.suppress(PortClosed):
                        self._send_target(port)

    def emergency_stop(self) -> None:
        """Write a stop frame now, on the open port or by opening the device afresh."""
        port = self._port
        if port is not None and not port.stream.closed:
            with contextlib.suppress(OSError):
                os.write(port.fd, STOP_FRAME)  # a bare syscall: safe from any thread
                return
        with contextlib.suppress(OSError, ValueError):
            ser = serial.Serial(self.cfg.port, self.cfg.baud, timeout=0, write_timeout=0)
            try:
                ser.write(STOP_FRAME)
            finally:
                ser.close()

    # -- link ---------------------------------------------------------------------------

    async def run(self, ctx: PluginContext) -> None:
        commands = asyncio.create_task(self._follow_commands(ctx), name="kobuki-commands")
        try:
            await self._connect_loop(ctx)
        finally:
            await cancel_and_wait(commands)

    async def _connect_loop(self, ctx: PluginContext) -> None:
        backoff = Backoff(self.BACKOFF_MIN_S, self.cfg.reconnect_max_s)
        announce: bool = True

        def missing(exc: OSError) -> None:
            ctx.device("base", False, f"cannot open {self.cfg.port}: {exc}")
            ctx.log.warning("base port unavailable", port=self.cfg.port, error=str(exc))

        while True:
            port = await open_when_present(
                self.cfg.port, self.cfg.baud, backoff, missing if announce else None
            )
            self.stats.connects += 1
            self._port = port
            packets_before = self.stats.packets
            try:
                await self._session(ctx, port)
            except (PortClosed, LinkStalled) as exc:
                self.stats.link_errors += 1
                ctx.log.warning("base link lost", error=str(exc), kind=type(exc).__name__)
            finally:
                if not port.stream.closed:
                    with contextlib.suppress(PortClosed):
                        port.write(STOP_FRAME)  # last word to the base: stop
                self._port = None
                port.close()
                if self.alive:
                    self.alive = False
                    ctx.device("base", False, "link lost")
            announce = False  # the loss was logged; the port's absence needs no second line
            if self.stats.packets > packets_before:
                backoff.reset()
            await backoff.wait()

    async def _session(self, ctx: PluginContext, port: SerialPort) -> None:
        finder = PacketFinder()
        self.odometry.rebase()
        last_valid = time.monotonic()
        since_extra = self.EXTRA_EVERY
        while True:
            limit = self.cfg.link_timeout_s if self.alive else self.cfg.reopen_after_s
            wait = last_valid + limit - time.monotonic()
            if wait <= 0:
                if not self.alive:
                    raise LinkStalled(f"no valid packet for {self.cfg.reopen_after_s} s")
                # kobuki_core: not alive after link_timeout without a valid packet, and
                # then nothing is sent until the base talks again. One stop first: the
                # firmware holds the last command, and the other direction may still work.
                self.alive = False
                self.stats.link_timeouts += 1
                ctx.device("base", False, "no feedback")
                port.write(STOP_FRAME)
                continue
            try:
                async with asyncio.timeout(wait):
                    data = await port.read()
            except TimeoutError:
                continue
            payloads = finder.feed(data)
            self._count(finder)
            for payload in payloads:
                fb = decode_feedback(payload)
                self.stats.malformed_sub_payloads += fb.malformed
                self._extras(ctx, fb)
                if fb.core is None:
                    continue
                now = time.monotonic()
                last_valid = now
                self._publish(ctx, now, fb.core, fb.inertia)
                if not self.alive:
                    self.alive = True
                    ctx.device("base", True, f"firmware {self.firmware}" if self.firmware else "")
                self._send_target(port)
                since_extra += 1
                if self._missing_extras() and since_extra >= self.EXTRA_EVERY:
                    port.write(encode_request_extra(self._missing_extras()))
                    since_extra = 0

    def _count(self, finder: PacketFinder) -> None:
        s = self.stats
        s.packets += finder.packets
        s.bad_checksum += finder.bad_checksum
        s.bad_length += finder.bad_length
        s.bytes_skipped += finder.bytes_skipped
        finder.packets = finder.bad_checksum = finder.bad_length = finder.bytes_skipped = 0

    def _missing_extras(self) -> int:
        flags = 0
        if self.hardware is None:
            flags |= Extra.HARDWARE_VERSION
        if self.firmware is None:
            flags |= Extra.FIRMWARE_VERSION
        if self.udid is None:
            flags |= Extra.UDID
        return flags

    def _extras(self, ctx: PluginContext, fb: FeedbackPacket) -> None:
        if fb.hardware is not None:
            self.hardware = fb.hardware
        if fb.udid is not None:
            self.udid = fb.udid
        if fb.firmware is not None:
            if self.firmware is None:
                ctx.log.info(
                    "kobuki firmware", version=str(fb.firmware), hardware=str(self.hardware)
                )
                if fb.firmware.major != COMPATIBLE_FIRMWARE_MAJOR:
                    ctx.log.error(
                        "kobuki firmware major version is not 1; kobuki_core would refuse it",
                        version=str(fb.firmware),
                    )
            self.firmware = fb.firmware

    def _publish(
        self, ctx: PluginContext, now: float, core: CoreSensors, inertia: Inertia | None
    ) -> None:
        if self.odometry.update(core, inertia):
            o = self.odometry
            ctx.bus.publish(ODOM, Odometry(now, o.pose, o.v, o.omega))
        # Every packet: the safety layer must see a press within one 20 ms packet.
        ctx.bus.publish(
            BUMPER,
            Bumper(
                now,
                BumperBits(core.bumper & 0x07),
                CliffBits(core.cliff & 0x07),
                WheelDropBits(core.wheel_drop & 0x03),
            ),
        )
