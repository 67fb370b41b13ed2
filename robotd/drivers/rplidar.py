"""Slamtec RPLidar (A1, A2): the protocol codec, an async client and the ``rplidar`` plugin.

Byte layouts, quirks and test vectors are in docs/protocols.md §1. The codec half of this
module is pure (bytes in, numpy arrays and dataclasses out); the plugin drives the
recommended host flow of §1.10 (health, RESET on protection stop, motor, SCAN, health
re-check when samples stop, reconnect with backoff) and publishes one ``Scan`` per
revolution in base_link: the lidar measures clockwise, ROS-style consumers want
counter-clockwise, so angles are negated and the mounting yaw added.
"""

from __future__ import annotations

import asyncio
import collections
import enum
import math
import statistics
import struct
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from robotd.config import LidarConfig, RobotConfig
from robotd.drivers.serial import Backoff, LinkStalled, PortClosed, SerialPort, open_when_present
from robotd.messages import SCAN, Scan
from robotd.plugins import Plugin, PluginContext

U8Array = npt.NDArray[np.uint8]
F64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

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
    quality: U8Array
    angle_deg: F64Array
    distance_mm: F64Array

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


def frame_offsets(buf: U8Array) -> tuple[IntArray, int, int]:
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
    runs: list[IntArray] = []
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


def decode_frames(buf: U8Array, offsets: IntArray) -> Samples:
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


def capsule_samples(capsule: Capsule, next_start_q6: int) -> tuple[F64Array, F64Array, F64Array]:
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
        angles: list[F64Array] = []
        raws: list[F64Array] = []
        dists: list[F64Array] = []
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


# --------------------------------------------------------------------------- revolutions


@dataclass(frozen=True, eq=False)
class Revolution:
    """Samples from one S=1 sample up to (not including) the next; ``stamp`` is when the
    first one arrived, ``scan_time`` the time to the next revolution's first sample."""

    stamp: float
    scan_time: float
    samples: Samples


@dataclass
class RevolutionAssembler:
    """Cuts the sample stream into revolutions at S=1 (§1.8), as the SDK's grab does.

    Samples before the first S=1 are dropped (a partial revolution). Dropped and counted:
    a revolution with fewer than ``min_samples`` or more than ``max_samples``, and one more
    than ``MERGED`` times as long as the median of the last few (an S flag lost to
    corruption merges two revolutions; publishing 720° as one scan would smear it).
    A spurious S flag splits a revolution into two shorter ones, which are still true data.
    """

    MERGED = 1.5
    min_samples: int = 16
    max_samples: int = 4096
    revolutions: int = 0
    dropped: int = 0
    _recent: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=5))
    _parts: list[Samples] = field(default_factory=list)
    _count: int = 0
    _stamp: float | None = None

    def feed(self, samples: Samples, t: float) -> list[Revolution]:
        out: list[Revolution] = []
        cuts = np.flatnonzero(samples.start)
        prev = 0
        for cut in (*cuts.tolist(), len(samples)):
            piece = samples[prev:cut]
            if self._stamp is not None and len(piece):
                self._parts.append(piece)
                self._count += len(piece)
            if cut < len(samples):
                if self._stamp is not None:
                    rev = self._finish(t)
                    if rev is not None:
                        out.append(rev)
                self._stamp = t
                self._parts, self._count = [], 0
            prev = cut
        if self._count > self.max_samples:
            self.dropped += 1
            self._stamp, self._parts, self._count = None, [], 0
        return out

    def _finish(self, t: float) -> Revolution | None:
        assert self._stamp is not None
        n = self._count
        merged_revolution = bool(self._recent) and n > self.MERGED * statistics.median(self._recent)
        if not self.min_samples <= n <= self.max_samples or merged_revolution:
            self.dropped += 1
            return None
        self._recent.append(n)
        parts = self._parts
        merged = Samples(
            np.concatenate([p.start for p in parts]),
            np.concatenate([p.quality for p in parts]),
            np.concatenate([p.angle_deg for p in parts]),
            np.concatenate([p.distance_mm for p in parts]),
        )
        self.revolutions += 1
        return Revolution(self._stamp, t - self._stamp, merged)

    def reset(self) -> None:
        self._stamp, self._parts, self._count = None, [], 0


def in_sequence(angle_deg: F64Array, max_step_deg: float = 10.0) -> BoolArray:
    """True for samples whose angle follows on from a neighbour's in measurement order.

    The SDK's resync rule checks only 3 bits per sample, so a misaligned read after line
    noise yields a few bogus samples with random angles; real samples sit within a few
    degrees of both neighbours (express-scan compensation can step back up to 8°).
    """
    ok = np.zeros(angle_deg.shape[0], dtype=np.bool_)
    if angle_deg.shape[0] >= 2:
        step = np.abs((np.diff(angle_deg) + 180.0) % 360.0 - 180.0) < max_step_deg
        ok[1:] |= step
        ok[:-1] |= step
    return ok


def revolution_to_scan(
    rev: Revolution,
    mount_yaw_deg: float,
    range_min: float,
    range_max: float,
    mount_x: float = 0.0,
    mount_y: float = 0.0,
    plausible: BoolArray | None = None,
) -> Scan:
    """A revolution as a ``Scan`` in base_link: counter-clockwise radians sorted in
    [-π, π), metres, ``valid`` False for distance 0 or outside [range_min, range_max].

    The lidar measures clockwise from its 0° mark; base_link angles are counter-clockwise,
    so the angle is negated and the mounting yaw added. A lidar mounted off the base's
    centre (``mount_x``, ``mount_y``) has its returns re-expressed as range and bearing
    from the base_link origin, so ``Scan.points()`` are exact; the validity test applies to
    the range the lidar measured. ``plausible`` (e.g. :func:`in_sequence`) marks further
    samples invalid.
    """
    s = rev.samples
    lidar_angles = np.deg2rad(mount_yaw_deg - s.angle_deg)
    lidar_ranges = s.distance_mm / 1000.0
    valid = (s.distance_mm > 0.0) & (lidar_ranges >= range_min) & (lidar_ranges <= range_max)
    if plausible is not None:
        valid &= plausible
    if mount_x or mount_y:
        px = mount_x + lidar_ranges * np.cos(lidar_angles)
        py = mount_y + lidar_ranges * np.sin(lidar_angles)
        angles, ranges = np.arctan2(py, px), np.hypot(px, py)
    else:
        angles, ranges = lidar_angles, lidar_ranges
    angles = (angles + math.pi) % (2.0 * math.pi) - math.pi
    order = np.argsort(angles, kind="stable")
    return Scan(
        stamp=rev.stamp,
        angles=angles[order],
        ranges=ranges[order],
        valid=valid[order],
        quality=s.quality[order],
        range_min=range_min,
        range_max=range_max,
        scan_time=rev.scan_time,
    )


# --------------------------------------------------------------------------- async client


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


class RplidarPlugin(Plugin):
    """Publishes ``Scan`` on SCAN from the lidar at ``devices.lidar.port``."""

    name = "rplidar"
    devices = ("lidar",)
    shutdown_stage = 1

    BACKOFF_MIN_S = 0.05

    def __init__(self, robot: RobotConfig) -> None:
        super().__init__(robot)
        self.cfg: LidarConfig = robot.devices.lidar
        self.stats = RplidarStats()
        self.info: DeviceInfo | None = None
        self.health: Health | None = None
        self.sample_rate: SampleRate | None = None
        self._streaming = False

    async def run(self, ctx: PluginContext) -> None:
        backoff = Backoff(self.BACKOFF_MIN_S, self.cfg.reconnect_max_s)
        announce = True

        def missing(exc: OSError) -> None:
            ctx.device("lidar", False, f"cannot open {self.cfg.port}: {exc}")
            ctx.log.warning("lidar port unavailable", port=self.cfg.port, error=str(exc))

        while True:
            port = await open_when_present(
                self.cfg.port, self.cfg.baud, backoff, missing if announce else None
            )
            self.stats.connects += 1
            self._streaming = False
            try:
                await self._session(ctx, port)
            except (PortClosed, LinkStalled, LidarError) as exc:
                self.stats.link_errors += 1
                ctx.log.warning("lidar link lost", error=str(exc), kind=type(exc).__name__)
                ctx.device("lidar", False, str(exc))
                announce = False
            finally:
                port.close()
            if self._streaming:
                backoff.reset()
                announce = False
            await backoff.wait()

    async def _start(self, client: RplidarClient, motor: Motor | None) -> Motor:
        """Health (with RESET on protection stop), info, motor, SCAN (§1.10 steps 1-2)."""
        health = await client.get_health()
        if health.status == HealthStatus.ERROR:
            await client.reset()
            health = await client.get_health()
            if health.status == HealthStatus.ERROR:
                raise LidarError(f"protection stop persists after RESET (code {health.error_code})")
        self.health = health
        if motor is None:
            info = await client.get_info()
            self.info = info
            pwm_capable = False
            if info.major >= 2:
                try:
                    pwm_capable = bool(await client.get_acc_board_flag() & 1)
                except LinkStalled:
                    pwm_capable = False
            if info.firmware >= (1, 17):
                self.sample_rate = await client.get_samplerate()
            motor = Motor(client.port, pwm_capable, self.cfg.motor_pwm)
        motor.start()
        await client.start_scan(express=self.cfg.scan_mode == "express")
        return motor

    async def _session(self, ctx: PluginContext, port: SerialPort) -> None:
        """Start the lidar and publish its revolutions until the link fails."""
        client = RplidarClient(port, self.stats, self.cfg.request_timeout_s)
        decoder: SampleDecoder | CapsuleDecoder = (
            CapsuleDecoder() if self.cfg.scan_mode == "express" else SampleDecoder()
        )
        assembler = RevolutionAssembler()
        motor: Motor | None = None
        try:
            motor = await self._start(client, None)
            info = self.info
            assert info is not None
            ctx.log.info(
                "lidar scanning",
                model=info.model_name,
                firmware=info.firmware,
                pwm=motor.pwm_capable,
                dtr=motor.dtr_supported,  # False on a pty: no modem lines
                health=self.health,
            )
            if info.major != int(self.cfg.model[1]):
                ctx.log.warning("lidar model differs from config", found=info.model_name)
            if self.health is not None and self.health.status == HealthStatus.WARNING:
                ctx.log.warning("lidar health warning", code=self.health.error_code)
            base = (self.stats.samples, self.stats.bytes_skipped)
            base_revs = (self.stats.revolutions, self.stats.revolutions_dropped)
            progress = time.monotonic()
            while True:
                # Samples must keep coming, and must keep making revolutions: line noise
                # that only decodes to bogus samples is a stall too.
                now = time.monotonic()
                wait = min(
                    self.cfg.sample_timeout_s, progress + 2 * self.cfg.sample_timeout_s - now
                )
                try:
                    if wait <= 0:
                        raise TimeoutError
                    async with asyncio.timeout(wait):
                        data = await client.read_stream()
                except TimeoutError:
                    # §1.10 step 4: samples stopped; ask for health (it ends the scan),
                    # restart. No answer at all raises LinkStalled: reconnect.
                    self.stats.sample_timeouts += 1
                    ctx.log.warning("lidar samples timed out; checking health")
                    decoder.reset()
                    assembler.reset()
                    motor = await self._start(client, motor)
                    progress = time.monotonic()
                    continue
                now = time.monotonic()
                samples = decoder.feed(data)
                revs = assembler.feed(samples, now)
                self.stats.samples = base[0] + decoder.samples
                self.stats.bytes_skipped = base[1] + decoder.bytes_skipped
                self.stats.revolutions = base_revs[0] + assembler.revolutions
                self.stats.revolutions_dropped = base_revs[1] + assembler.dropped
                for rev in revs:
                    progress = now
                    plausible = in_sequence(rev.samples.angle_deg)
                    self.stats.samples_out_of_sequence += int((~plausible).sum())
                    scan = revolution_to_scan(
                        rev,
                        self.cfg.mount_yaw_deg,
                        self.cfg.range_min,
                        self.cfg.range_max,
                        self.cfg.mount_x,
                        self.cfg.mount_y,
                        plausible,
                    )
                    ctx.bus.publish(SCAN, scan)
                    if not self._streaming:
                        self._streaming = True
                        ctx.device("lidar", True, info.model_name)
        finally:
            if not port.stream.closed:
                # §1.10 step 5: STOP, wait ≥1 ms, motor off. Best effort: the port may
                # be half gone, and a cancelled task gets no second chance.
                try:
                    await client.stop()
                    if motor is not None:
                        motor.stop()
                except (PortClosed, OSError) as exc:
                    ctx.log.debug("lidar stop failed", error=str(exc))
