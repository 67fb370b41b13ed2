"""Slamtec RPLidar (A1, A2) wire protocol: requests, response descriptors and payloads,
SCAN samples and EXPRESS_SCAN capsules (docs/protocols.md §1).

Pure: bytes in, numpy arrays and dataclasses out; no asyncio, no serial port. The device
emulator (robotd/sim/rplidar_emu.py) speaks through this module too.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from robotd.arrays import BoolArray, FloatArray, IndexArray, UInt8Array

SYNC = 0xA5
SYNC2 = 0x5A
PAYLOAD_FLAG = 0x80
DESCRIPTOR_LEN = 7
SAMPLE_LEN = 5
MAX_MOTOR_PWM = 1023
DEFAULT_MOTOR_PWM = 660
LEGACY_SAMPLE_US = 476
"""The SDK's sample duration when the firmware predates GET_SAMPLERATE (fw < 1.17)."""


class Cmd(enum.IntEnum):
    STOP = 0x25
    RESET = 0x40
    SCAN = 0x20
    FORCE_SCAN = 0x21
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    EXPRESS_SCAN = 0x82
    GET_LIDAR_CONF = 0x84
    SET_MOTOR_PWM = 0xF0
    GET_ACC_BOARD_FLAG = 0xFF


class DataType(enum.IntEnum):
    DEVINFO = 0x04
    DEVHEALTH = 0x06
    SAMPLE_RATE = 0x15
    MEASUREMENT = 0x81
    CAPSULED = 0x82
    LIDAR_CONF = 0x20
    ACC_BOARD_FLAG = 0xFF


class HealthStatus(enum.IntEnum):
    GOOD = 0
    WARNING = 1
    ERROR = 2
    """Protection stop: RESET, then check again (§1.6)."""


# --------------------------------------------------------------------------- requests


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """``A5 CMD`` or, when CMD has bit 7 set, ``A5 CMD SIZE PAYLOAD XOR`` (§1.2)."""
    if not cmd & PAYLOAD_FLAG:
        if payload:
            raise ValueError(f"command 0x{cmd:02X} carries no payload")
        return bytes((SYNC, cmd))
    if len(payload) > 255:
        raise ValueError("payload longer than 255 bytes")
    head = bytes((SYNC, cmd, len(payload))) + payload
    checksum = 0
    for b in head:
        checksum ^= b
    return head + bytes((checksum,))


def encode_motor_pwm(pwm: int) -> bytes:
    if not 0 <= pwm <= MAX_MOTOR_PWM:
        raise ValueError(f"PWM {pwm} outside 0..{MAX_MOTOR_PWM}")
    return encode_request(Cmd.SET_MOTOR_PWM, struct.pack("<H", pwm))


@dataclass(frozen=True, slots=True)
class Request:
    cmd: int
    payload: bytes = b""


@dataclass
class RequestParser:
    """Host→lidar requests out of a byte stream, as the device firmware sees them.

    Hunts for A5; a payload request whose XOR fails is dropped and counted, and the hunt
    resumes after its A5 (used by the emulator).
    """

    bad_checksum: int = 0
    bytes_skipped: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Request]:
        self._buf += data
        buf = self._buf
        out: list[Request] = []
        pos = 0
        while pos < len(buf):
            if buf[pos] != SYNC:
                pos += 1
                self.bytes_skipped += 1
                continue
            if pos + 2 > len(buf):
                break
            cmd = buf[pos + 1]
            if not cmd & PAYLOAD_FLAG:
                out.append(Request(cmd))
                pos += 2
                continue
            if pos + 3 > len(buf):
                break
            size = buf[pos + 2]
            end = pos + 3 + size + 1
            if end > len(buf):
                break
            checksum = 0
            for b in buf[pos : end - 1]:
                checksum ^= b
            if checksum != buf[end - 1]:
                self.bad_checksum += 1
                self.bytes_skipped += 1
                pos += 1
                continue
            out.append(Request(cmd, bytes(buf[pos + 3 : end - 1])))
            pos = end
        del buf[:pos]
        return out

    def discard_partial(self) -> int:
        """Drop an unfinished request (its bytes stopped coming: an inter-byte timeout)."""
        n = len(self._buf)
        self.bytes_skipped += n
        self._buf.clear()
        return n


# --------------------------------------------------------------------------- responses


@dataclass(frozen=True, slots=True)
class Descriptor:
    """``A5 5A`` + u32 (size | mode << 30) + type (§1.4)."""

    size: int
    mode: int
    dtype: int

    def encode(self) -> bytes:
        return bytes((SYNC, SYNC2)) + struct.pack("<IB", self.size | (self.mode << 30), self.dtype)

    @classmethod
    def decode(cls, raw: bytes) -> Descriptor:
        if len(raw) != DESCRIPTOR_LEN or raw[0] != SYNC or raw[1] != SYNC2:
            raise ValueError(f"not a response descriptor: {raw.hex(' ')}")
        word, dtype = struct.unpack_from("<IB", raw, 2)
        return cls(word & 0x3FFFFFFF, word >> 30, dtype)


INFO_DESCRIPTOR = Descriptor(20, 0, DataType.DEVINFO)
HEALTH_DESCRIPTOR = Descriptor(3, 0, DataType.DEVHEALTH)
SAMPLERATE_DESCRIPTOR = Descriptor(4, 0, DataType.SAMPLE_RATE)
SCAN_DESCRIPTOR = Descriptor(5, 1, DataType.MEASUREMENT)
EXPRESS_DESCRIPTOR = Descriptor(84, 1, DataType.CAPSULED)
ACC_BOARD_DESCRIPTOR = Descriptor(4, 0, DataType.ACC_BOARD_FLAG)


def find_descriptor(buf: bytes | bytearray, expected: Descriptor) -> tuple[int, int]:
    """Where ``expected`` starts in ``buf``: (offset or -1, bytes safe to discard).

    Like the SDK's header hunt (A5, then 5A, else restart), but the whole descriptor must
    match what the request asked for, so stray sample bytes that happen to read A5 5A are
    skipped instead of parsed.
    """
    want = expected.encode()
    pos = 0
    while True:
        i = buf.find(SYNC, pos)
        if i < 0:
            return -1, len(buf)
        if len(buf) - i < DESCRIPTOR_LEN:
            return -1, i
        if buf[i : i + DESCRIPTOR_LEN] == want:
            return i, i
        pos = i + 1


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """GET_INFO payload (§1.5): model byte, firmware (major, minor), hardware, serial."""

    model: int
    firmware: tuple[int, int]
    hardware: int
    serial: bytes

    @property
    def major(self) -> int:
        return self.model >> 4

    @property
    def model_name(self) -> str:
        return f"A{self.model >> 4}M{self.model & 0x0F}"

    @property
    def serial_hex(self) -> str:
        return self.serial.hex().upper()

    def encode(self) -> bytes:
        if len(self.serial) != 16:
            raise ValueError("the serial number is 16 bytes")
        major, minor = self.firmware
        return struct.pack("<BBBB", self.model, minor, major, self.hardware) + self.serial

    @classmethod
    def decode(cls, raw: bytes) -> DeviceInfo:
        if len(raw) != 20:
            raise ValueError(f"GET_INFO payload is 20 bytes, got {len(raw)}")
        return cls(raw[0], (raw[2], raw[1]), raw[3], bytes(raw[4:20]))


@dataclass(frozen=True, slots=True)
class Health:
    """GET_HEALTH payload (§1.6). error_code is little-endian (the PyPI clients get it wrong)."""

    status: int
    error_code: int = 0

    def encode(self) -> bytes:
        return struct.pack("<BH", self.status, self.error_code)

    @classmethod
    def decode(cls, raw: bytes) -> Health:
        if len(raw) != 3:
            raise ValueError(f"GET_HEALTH payload is 3 bytes, got {len(raw)}")
        status, code = struct.unpack("<BH", raw)
        return cls(status, code)


@dataclass(frozen=True, slots=True)
class SampleRate:
    """GET_SAMPLERATE payload (§1.7): µs per sample in standard and express modes."""

    standard_us: int
    express_us: int

    def encode(self) -> bytes:
        return struct.pack("<HH", self.standard_us, self.express_us)

    @classmethod
    def decode(cls, raw: bytes) -> SampleRate:
        if len(raw) != 4:
            raise ValueError(f"GET_SAMPLERATE payload is 4 bytes, got {len(raw)}")
        return cls(*struct.unpack("<HH", raw))


def encode_acc_board_flag(flags: int) -> bytes:
    return struct.pack("<I", flags)


def decode_acc_board_flag(raw: bytes) -> int:
    if len(raw) != 4:
        raise ValueError(f"GET_ACC_BOARD_FLAG payload is 4 bytes, got {len(raw)}")
    return int(struct.unpack("<I", raw)[0])


# --------------------------------------------------------------------------- SCAN samples


@dataclass(frozen=True, eq=False)
class Samples:
    """Decoded SCAN samples: start flag, quality 0..63, clockwise angle (deg), distance (mm)."""

    start: BoolArray
    quality: UInt8Array
    angle_deg: FloatArray
    distance_mm: FloatArray

    def __len__(self) -> int:
        return int(self.start.shape[0])

    @classmethod
    def empty(cls) -> Samples:
        return cls(
            np.zeros(0, np.bool_), np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.float64)
        )

    def __getitem__(self, index: slice) -> Samples:
        return Samples(
            self.start[index], self.quality[index], self.angle_deg[index], self.distance_mm[index]
        )


def encode_samples(
    start: npt.ArrayLike,
    quality: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
) -> bytes:
    """5-byte SCAN samples (§1.8); angle rounded to q6, distance to q2."""
    s = np.asarray(start, dtype=np.bool_)
    q = np.clip(np.asarray(quality, dtype=np.int64), 0, 63)
    a = np.round(np.asarray(angle_deg, dtype=np.float64) * 64.0).astype(np.int64) % (360 * 64)
    d_q2 = np.clip(np.round(np.asarray(distance_mm, dtype=np.float64) * 4.0), 0, 0xFFFF)
    d = d_q2.astype(np.int64)
    out = np.empty((s.shape[0], SAMPLE_LEN), dtype=np.uint8)
    out[:, 0] = (q << 2) | np.where(s, 0b01, 0b10)
    word = (a << 1) | 1
    out[:, 1] = word & 0xFF
    out[:, 2] = word >> 8
    out[:, 3] = d & 0xFF
    out[:, 4] = d >> 8
    return out.tobytes()


def frame_offsets(buf: UInt8Array) -> tuple[IndexArray, int, int]:
    """Where the SDK's resync rule finds 5-byte samples in ``buf`` (§1.8).

    Returns (offsets of accepted samples, bytes consumed, bytes skipped). Byte 0 must have
    S != !S and byte 1 the check bit; a byte failing at position 0 is dropped, and a failure
    at position 1 drops both bytes. Bytes 2-4 are unchecked. Runs of aligned samples are
    tested 256 at a time with numpy; the byte-wise rule only runs at a failure or in the
    tail. An incomplete sample that passed its checks so far is left for the next call.
    :func:`frame_offsets_reference` is the byte-at-a-time original.
    """
    n = int(buf.shape[0])
    pos = 0
    skipped = 0
    runs: list[IndexArray] = []
    while pos < n:
        k = min((n - pos) // SAMPLE_LEN, 256)
        m = 0
        if k:
            b0 = buf[pos : pos + SAMPLE_LEN * k : SAMPLE_LEN]
            b1 = buf[pos + 1 : pos + SAMPLE_LEN * k : SAMPLE_LEN]
            ok = (((b0 ^ (b0 >> 1)) & b1) & 1).astype(np.bool_)
            m = k if bool(ok.all()) else int(np.argmin(ok))
            if m:
                runs.append(pos + SAMPLE_LEN * np.arange(m, dtype=np.intp))
                pos += SAMPLE_LEN * m
            if m == k and n - pos >= SAMPLE_LEN:
                continue
        if pos >= n:
            break
        c0 = int(buf[pos])
        if not (c0 ^ (c0 >> 1)) & 1:
            step = 1
        elif pos + 1 < n and not buf[pos + 1] & 1:
            step = 2
        else:
            break  # a sample that starts well but is not complete yet
        pos += step
        skipped += step
    offsets = np.concatenate(runs) if runs else np.zeros(0, dtype=np.intp)
    return offsets, pos, skipped


def frame_offsets_reference(data: bytes) -> tuple[list[int], int, int]:
    """The SDK's byte-at-a-time sample assembler, for checking :func:`frame_offsets`."""
    offsets: list[int] = []
    skipped = 0
    recv = 0
    start = 0
    consumed = 0
    for i, c in enumerate(data):
        if recv == 0:
            if not ((c ^ (c >> 1)) & 1):
                skipped += 1
                consumed = i + 1
                continue
            start = i
        elif recv == 1 and not c & 1:
            recv = 0
            skipped += 2
            consumed = i + 1
            continue
        recv += 1
        if recv == SAMPLE_LEN:
            offsets.append(start)
            recv = 0
            consumed = i + 1
    return offsets, consumed, skipped


def decode_frames(buf: UInt8Array, offsets: IndexArray) -> Samples:
    rows = buf[offsets[:, None] + np.arange(SAMPLE_LEN)].astype(np.uint32)
    angle_q6 = ((rows[:, 1] | (rows[:, 2] << 8)) >> 1).astype(np.float64)
    dist_q2 = (rows[:, 3] | (rows[:, 4] << 8)).astype(np.float64)
    return Samples(
        (rows[:, 0] & 1).astype(np.bool_),
        (rows[:, 0] >> 2).astype(np.uint8),
        angle_q6 / 64.0,
        dist_q2 / 4.0,
    )


@dataclass
class SampleDecoder:
    """Streaming SCAN decoder: bytes in, :class:`Samples` out, resynchronising on garbage."""

    samples: int = 0
    bytes_skipped: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> Samples:
        self._buf += data
        arr = np.frombuffer(self._buf, dtype=np.uint8)
        offsets, consumed, skipped = frame_offsets(arr)
        out = decode_frames(arr, offsets) if offsets.shape[0] else Samples.empty()
        del arr
        del self._buf[:consumed]
        self.samples += len(out)
        self.bytes_skipped += skipped
        return out

    def reset(self) -> None:
        self._buf.clear()


# --------------------------------------------------------------------------- EXPRESS_SCAN

CAPSULE_LEN = 84
CABINS = 16
CAPSULE_SAMPLES = 2 * CABINS
MAX_EXPRESS_MM = (1 << 14) - 1
EXPRESS_QUALITY = 47
"""Capsules carry no quality; like the SDK, report a fixed one for every return."""


@dataclass(frozen=True, eq=False)
class Capsule:
    """One legacy express-scan capsule (§1.9): a start angle and 32 (distance, dθ) pairs.

    ``dtheta_q3`` is the 6-bit angle compensation in 1/8 degree, taken unsigned and
    subtracted as the SDK does (the manual calls the top bit a sign; check on hardware).
    """

    start_q6: int
    new_scan: bool
    distance_mm: npt.NDArray[np.int64]
    dtheta_q3: npt.NDArray[np.int64]

    def encode(self) -> bytes:
        if self.distance_mm.shape != (CAPSULE_SAMPLES,) or self.dtheta_q3.shape != (32,):
            raise ValueError(f"a capsule carries {CAPSULE_SAMPLES} samples")
        d = np.clip(self.distance_mm, 0, MAX_EXPRESS_MM).astype(np.int64)
        o = np.clip(self.dtheta_q3, 0, 63).astype(np.int64)
        cabins = np.empty((CABINS, 5), dtype=np.uint8)
        w1 = (d[0::2] << 2) | ((o[0::2] >> 4) & 0x3)
        w2 = (d[1::2] << 2) | ((o[1::2] >> 4) & 0x3)
        cabins[:, 0], cabins[:, 1] = w1 & 0xFF, w1 >> 8
        cabins[:, 2], cabins[:, 3] = w2 & 0xFF, w2 >> 8
        cabins[:, 4] = (o[0::2] & 0xF) | ((o[1::2] & 0xF) << 4)
        body = struct.pack("<H", (self.start_q6 & 0x7FFF) | (0x8000 if self.new_scan else 0))
        body += cabins.tobytes()
        checksum = 0
        for b in body:
            checksum ^= b
        return bytes((0xA0 | (checksum & 0xF), 0x50 | (checksum >> 4))) + body

    @classmethod
    def decode(cls, raw: bytes | bytearray) -> Capsule | None:
        """None unless the sync nibbles and the checksum (XOR of bytes 2..83) hold."""
        if len(raw) != CAPSULE_LEN or raw[0] >> 4 != 0xA or raw[1] >> 4 != 0x5:
            return None
        checksum = 0
        for b in raw[2:]:
            checksum ^= b
        if checksum != (raw[0] & 0xF) | ((raw[1] & 0xF) << 4):
            return None
        word = raw[2] | (raw[3] << 8)
        cab = np.frombuffer(bytes(raw[4:]), dtype=np.uint8).reshape(CABINS, 5).astype(np.int64)
        w1 = cab[:, 0] | (cab[:, 1] << 8)
        w2 = cab[:, 2] | (cab[:, 3] << 8)
        dist = np.empty(CAPSULE_SAMPLES, dtype=np.int64)
        dth = np.empty(CAPSULE_SAMPLES, dtype=np.int64)
        dist[0::2], dist[1::2] = w1 >> 2, w2 >> 2
        dth[0::2] = (cab[:, 4] & 0xF) | ((w1 & 0x3) << 4)
        dth[1::2] = (cab[:, 4] >> 4) | ((w2 & 0x3) << 4)
        return cls(word & 0x7FFF, bool(word & 0x8000), dist, dth)


def capsule_samples(
    capsule: Capsule, next_start_q6: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(angle_deg, raw_angle_deg, distance_mm) of a capsule's 32 samples.

    raw = start + k·Δ/32 and angle = raw − dθ_k, where Δ is the angle to the next capsule's
    start, so a capsule decodes only once the next one came (§1.9).
    """
    start = capsule.start_q6 / 64.0
    delta = ((next_start_q6 - capsule.start_q6) % (360 * 64)) / 64.0
    k = np.arange(CAPSULE_SAMPLES, dtype=np.float64)
    raw = start + k * delta / CAPSULE_SAMPLES
    angle = (raw - capsule.dtheta_q3 / 8.0) % 360.0
    return angle, raw % 360.0, capsule.distance_mm.astype(np.float64)


@dataclass
class CapsuleDecoder:
    """Streaming EXPRESS_SCAN decoder: bytes in, :class:`Samples` out.

    Hunts for the A/5 sync nibbles and checks the XOR; a failed candidate drops one byte.
    A capsule is decoded when the next one follows it directly; one followed by a gap
    (damaged bytes in between) is dropped, since its Δ is unknown. A new revolution starts
    where the raw (uncompensated) angle decreases (§1.9): ``start`` is set there.
    """

    capsules: int = 0
    bad_checksum: int = 0
    bytes_skipped: int = 0
    dropped: int = 0
    samples: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _prev: Capsule | None = None
    _last_raw: float = -1.0

    def feed(self, data: bytes) -> Samples:
        self._buf += data
        buf = self._buf
        angles: list[FloatArray] = []
        raws: list[FloatArray] = []
        dists: list[FloatArray] = []
        pos = 0
        while len(buf) - pos >= CAPSULE_LEN:
            if buf[pos] >> 4 != 0xA or buf[pos + 1] >> 4 != 0x5:
                pos += 1
                self.bytes_skipped += 1
                self._gap()
                continue
            cap = Capsule.decode(buf[pos : pos + CAPSULE_LEN])
            if cap is None:
                self.bad_checksum += 1
                pos += 1
                self.bytes_skipped += 1
                self._gap()
                continue
            pos += CAPSULE_LEN
            self.capsules += 1
            if cap.new_scan:
                self._gap()
            if self._prev is not None:
                a, r, d = capsule_samples(self._prev, cap.start_q6)
                angles.append(a)
                raws.append(r)
                dists.append(d)
            self._prev = cap
        del buf[:pos]
        if not angles:
            return Samples.empty()
        angle = np.concatenate(angles)
        raw = np.concatenate(raws)
        dist = np.concatenate(dists)
        previous = np.concatenate(([self._last_raw], raw[:-1]))
        self._last_raw = float(raw[-1])
        out = Samples(
            raw < previous,
            np.where(dist > 0, EXPRESS_QUALITY, 0).astype(np.uint8),
            angle,
            dist,
        )
        self.samples += len(out)
        return out

    def _gap(self) -> None:
        if self._prev is not None:
            self.dropped += 1
            self._prev = None

    def reset(self) -> None:
        self._buf.clear()
        self._prev = None
        self._last_raw = -1.0
