"""Yujin Kobuki wire protocol (docs/protocols.md §2): framing, the packet finder, feedback
sub-payloads, commands and the Base Control (speed, radius) semantics.

Framing is ``AA 55 LEN PAYLOAD CS`` both ways; the payload is a list of (ID, SUBLEN, DATA)
sub-payloads. Pure: struct only, no numpy, no asyncio, no serial port, so the emulator and
``robotd base stop`` import it cheaply.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field

STX = b"\xaa\x55"
MIN_LEN = 3
"""Smallest payload: one sub-payload with one data byte (§2.2)."""

BAUD = 115200
"""The base's only line rate, 8N1 (§2.1)."""
FEEDBACK_HZ = 50.0
WHEEL_BASE_M = 0.230
WHEEL_RADIUS_M = 0.035
TICK_TO_RAD: float = struct.unpack("<f", struct.pack("<f", 0.002436916871363930187454))[0]
"""kobuki_core writes it as a float literal, so it is float32 (§2.7)."""
METRES_PER_TICK = TICK_TO_RAD * WHEEL_RADIUS_M
"""Wheel travel per encoder tick: the one figure the driver, the emulator's worlds and the
tests' unicycles count ticks with."""
MAX_SPEED_M_S = 0.7
"""The base's top speed (§2.7); no wheel runs faster."""
COMPATIBLE_FIRMWARE_MAJOR = 1
"""kobuki_core refuses any other firmware major version (§2.3)."""


class Feedback(enum.IntEnum):
    CORE_SENSORS = 0x01
    DOCK_IR = 0x03
    INERTIA = 0x04
    CLIFF = 0x05
    CURRENT = 0x06
    HARDWARE_VERSION = 0x0A
    FIRMWARE_VERSION = 0x0B
    RAW_GYRO = 0x0D
    GP_INPUT = 0x10
    UDID = 0x13


SUBLEN: dict[int, int] = {
    Feedback.CORE_SENSORS: 15,
    Feedback.DOCK_IR: 3,
    Feedback.INERTIA: 7,
    Feedback.CLIFF: 6,
    Feedback.CURRENT: 2,
    Feedback.GP_INPUT: 16,
    Feedback.UDID: 12,
}
"""The fixed SUBLEN of each known sub-payload (§2.3); versions take 2 or 4, raw gyro 2 + 6N.
A base sends dock IR, cliff, current, raw gyro and GP input in every packet; the driver
uses none of them but checks their lengths like the others'."""


class CommandId(enum.IntEnum):
    """The sub-payload id of each command the host sends (protocols.md §2.6); not a command
    itself (those are :class:`BaseControl`, ... as decoded, the ``encode_*`` bytes as sent)."""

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
    def decode(cls, ident: int, data: bytes) -> Version:
        """4 bytes, or the 2-byte u16 code of the first firmwares, which kobuki_core maps
        by a table; a code it does not know is 0.0.0 (an incompatible major)."""
        if len(data) == 2:
            code = struct.unpack("<H", data)[0]
            table = OLD_FIRMWARE if ident == Feedback.FIRMWARE_VERSION else OLD_HARDWARE
            return table.get(code, cls(0, 0, 0))
        return cls(data[2], data[1], data[0])

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch}"


OLD_FIRMWARE = {
    123: Version(1, 0, 0),
    10100: Version(1, 1, 0),
    110: Version(1, 1, 0),
    10101: Version(1, 1, 1),
    111: Version(1, 1, 1),
}
OLD_HARDWARE = {104: Version(1, 0, 4)}


@dataclass(frozen=True, slots=True)
class DockIR:
    """Docking IR, ID 0x03: right, central, left signal bits (§2.3)."""

    right: int = 0
    central: int = 0
    left: int = 0

    def encode(self) -> bytes:
        return sub_payload(Feedback.DOCK_IR, bytes((self.right, self.central, self.left)))


@dataclass(frozen=True, slots=True)
class CliffADC:
    """Cliff PSD ADC, ID 0x05: right, central, left, 0..4095 (§2.3)."""

    right: int = 0
    central: int = 0
    left: int = 0

    def encode(self) -> bytes:
        return sub_payload(Feedback.CLIFF, struct.pack("<HHH", self.right, self.central, self.left))


@dataclass(frozen=True, slots=True)
class MotorCurrent:
    """Current, ID 0x06: left, right motor in 10 mA (one byte each, as kobuki_core reads it)."""

    left: int = 0
    right: int = 0

    def encode(self) -> bytes:
        return sub_payload(Feedback.CURRENT, bytes((self.left, self.right)))


@dataclass(frozen=True, slots=True)
class RawGyro:
    """Raw 3-axis gyro, ID 0x0D: a frame id and N (x, y, z) u16 readings, SUBLEN 2 + 6N."""

    frame_id: int
    readings: tuple[tuple[int, int, int], ...]

    def encode(self) -> bytes:
        values = [v & 0xFFFF for xyz in self.readings for v in xyz]
        body = bytes((self.frame_id & 0xFF, len(values))) + struct.pack(f"<{len(values)}H", *values)
        return sub_payload(Feedback.RAW_GYRO, body)


@dataclass(frozen=True, slots=True)
class GpInput:
    """General purpose input, ID 0x10: u16 digital in, 4 u16 analog in, 3 u16 unused."""

    digital: int = 0
    analog: tuple[int, int, int, int] = (0, 0, 0, 0)

    def encode(self) -> bytes:
        return sub_payload(
            Feedback.GP_INPUT, struct.pack("<5H", self.digital, *self.analog) + bytes(6)
        )


def sub_payload_ok(ident: int, data: bytes) -> bool:
    """Whether a known sub-payload has the length kobuki_core accepts for it."""
    n = len(data)
    if ident == Feedback.RAW_GYRO:
        return n >= 2 and data[1] % 3 == 0 and n == 2 + 2 * data[1]
    if ident in (Feedback.HARDWARE_VERSION, Feedback.FIRMWARE_VERSION):
        return n in (2, 4)
    return n == SUBLEN.get(ident, -1)


OptionalSubPayload = DockIR | CliffADC | MotorCurrent | RawGyro | GpInput


@dataclass(frozen=True, slots=True)
class FeedbackPacket:
    """What one feedback packet carried that the driver uses; absent ones are None."""

    core: CoreSensors | None = None
    inertia: Inertia | None = None
    hardware: Version | None = None
    firmware: Version | None = None
    udid: tuple[int, int, int] | None = None
    malformed: int = 0
    """Sub-payloads skipped: a known ID with the wrong SUBLEN, or a truncated tail."""
    optional: tuple[OptionalSubPayload, ...] = ()
    """Sent after core and inertia, in this order (what the emulator adds; never decoded)."""

    def encode(self) -> bytes:
        """The payload (no framing) in the order the base sends it: by ID."""
        parts = []
        if self.core is not None:
            parts.append(self.core.encode())
        if self.inertia is not None:
            parts.append(self.inertia.encode())
        parts += [extra.encode() for extra in self.optional]
        if self.hardware is not None:
            parts.append(self.hardware.encode(Feedback.HARDWARE_VERSION))
        if self.firmware is not None:
            parts.append(self.firmware.encode(Feedback.FIRMWARE_VERSION))
        if self.udid is not None:
            parts.append(sub_payload(Feedback.UDID, struct.pack("<III", *self.udid)))
        return b"".join(parts)


def decode_feedback(payload: bytes) -> FeedbackPacket:
    """Parse the sub-payloads we use and check the length of every known one; unknown IDs
    are skipped by their SUBLEN (§2.2)."""
    core = inertia = hardware = firmware = udid = None
    pieces, leftover = split_sub_payloads(payload)
    malformed = 1 if leftover else 0
    for ident, data in pieces:
        if ident not in Feedback._value2member_map_:
            continue
        if not sub_payload_ok(ident, data):
            malformed += 1
        elif ident == Feedback.CORE_SENSORS:
            core = CoreSensors.decode(data)
        elif ident == Feedback.INERTIA:
            inertia = Inertia.decode(data)
        elif ident == Feedback.HARDWARE_VERSION:
            hardware = Version.decode(ident, data)
        elif ident == Feedback.FIRMWARE_VERSION:
            firmware = Version.decode(ident, data)
        elif ident == Feedback.UDID:
            a, b, c = struct.unpack("<III", data)
            udid = (a, b, c)
    return FeedbackPacket(core, inertia, hardware, firmware, udid, malformed)


# --------------------------------------------------------------------------- commands


def encode_base_control(speed_mm_s: int, radius_mm: int) -> bytes:
    return encode_packet(
        sub_payload(CommandId.BASE_CONTROL, struct.pack("<hh", speed_mm_s, radius_mm))
    )


STOP_FRAME = encode_base_control(0, 0)


def encode_sound_sequence(sequence: int) -> bytes:
    return encode_packet(sub_payload(CommandId.SOUND_SEQUENCE, bytes((sequence,))))


def encode_request_extra(flags: int) -> bytes:
    return encode_packet(sub_payload(CommandId.REQUEST_EXTRA, struct.pack("<H", flags)))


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
        if ident == CommandId.BASE_CONTROL and len(data) == 4:
            speed, radius = struct.unpack("<hh", data)
            out.append(BaseControl(speed, radius))
        elif ident == CommandId.SOUND_SEQUENCE and len(data) == 1:
            out.append(SoundSequence(data[0]))
        elif ident == CommandId.REQUEST_EXTRA and len(data) == 2:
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
