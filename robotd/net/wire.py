"""The peer wire format (§3.2.3, made robust): authenticated, bounded, validated frames.

A frame on the TCP stream is::

    u32 big-endian N | payload (N - 32 bytes, msgpack) | HMAC-SHA256 tag (32 bytes)

and the payload is the envelope ``[version, type, sender, recipient, counter, body]``.

Why this shape:

* The length prefix is checked against :attr:`Limits.max_frame_bytes` before a single byte of
  the frame is buffered, and the tag is checked before the payload is parsed, so a sender
  without the fleet key can make us hash at most one bounded frame and nothing else.
* The tag covers the sender's and the recipient's names and a counter that must increase
  on each frame of a connection: a frame cannot be forged, replayed on the same connection,
  reflected back at its sender or replayed to another robot.
* Replays of whole recorded connections are stopped by a challenge: the listening side opens
  each connection with a fresh random nonce, and the dialler's hello must carry it. The
  hello also carries the dialler's per-boot session id, so a restart of a peer is seen as
  such (its counters start again under a new nonce; nothing needs to be remembered across
  connections).
* Grids travel zlib-compressed (a 400×400 map of 160 kB becomes ~8 kB at level 6, see
  bench/net.py), only when their version changed, and are decompressed into exactly
  ``width × height`` bytes after the dimensions were checked against
  :attr:`Limits.max_map_cells`; a compression bomb stops at that size.
* Before the hello authenticates a connection, frames may not exceed
  :data:`HANDSHAKE_FRAME_BYTES`: a client without the key makes us buffer 512 bytes.
* Every field is validated (types, finite floats, ranges, names, dtype and cell values)
  into the robot's own message types, and every position, resolution and map size against
  what is physically possible (:mod:`robotd.limits`, the config's ``limits``); anything else
  raises a :class:`WireError` subclass, whose ``reason`` names the counter the plugin
  increments.

A change of any body layout bumps :data:`PROTOCOL_VERSION`; frames of another version are
rejected with :class:`UnsupportedVersion` rather than misread.

Pure code: no sockets, no asyncio; :class:`InboundSession` and :class:`OutboundSession` are
the two ends of one connection as state machines fed with bytes.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import os
import re
import stat
import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from robotd.config import LimitsConfig, RobotConfig
from robotd.frames import Pose2D, wrap_angle
from robotd.limits import OutOfBounds, check_map_header, check_pose, check_position
from robotd.messages import Int8Array, MergeResult, OccupancyGrid

PROTOCOL_VERSION = 1
LEN_BYTES = 4
TAG_BYTES = 32
NONCE_BYTES = 16
SESSION_BYTES = 16
MIN_KEY_BYTES = 16
MAX_ANGLE = 1.0e3
"""Largest |angle| accepted before wrapping, radians (anything larger is garbage)."""
MAX_SCORE = 1.0e9
MAX_TEXT = 256
HANDSHAKE_FRAME_BYTES = 512
"""Largest frame before authentication (a hello or challenge takes ~100 bytes): a client
without the key cannot make us buffer more than this."""
_DOMAIN = b"robotd-net\x00"
_LEN = struct.Struct(">I")
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_TEXT = re.compile(r"[ -~]*")
_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, msgpack.UnpackException)


class MsgType(enum.IntEnum):
    CHALLENGE = 0
    HELLO = 1
    STATE = 2
    MAP = 3
    MERGE = 4


class WireError(Exception):
    """Anything wrong with received bytes. The connection they came on must be closed."""

    reason = "wire"


class FrameTooLarge(WireError):
    reason = "too_large"


class MalformedFrame(WireError):
    reason = "malformed"


class BadMac(WireError):
    reason = "bad_mac"


class UnsupportedVersion(WireError):
    reason = "version"


class InvalidMessage(WireError):
    reason = "invalid"


class BeyondLimits(InvalidMessage):
    """A well-formed value that is not physically possible (robotd/limits.py)."""

    reason = "out_of_bounds"


class ReplayError(WireError):
    reason = "replay"


class ProtocolError(WireError):
    reason = "protocol"


class KeyFileError(Exception):
    """The fleet key file is missing, unreadable or too short."""


def load_key(path: Path, owner_only: bool = True) -> bytes:
    """The fleet key: the file's bytes without surrounding whitespace (at least 16 bytes).

    Generate one with ``head -c 32 /dev/urandom | base64 > fleet.key; chmod 600 fleet.key``.
    Whoever reads it can join the fleet and steer its robots, so a file that its group or
    others may read is refused (``owner_only``). A systemd credential is exempt: systemd
    makes it readable by the service's user alone, with an ACL whose mask shows as group
    bits (``stat`` reads 0440 although no group can read it).
    """
    try:
        with open(path, "rb") as f:
            mode = stat.S_IMODE(os.fstat(f.fileno()).st_mode)
            key = f.read(64 * 1024).strip()
    except OSError as exc:
        raise KeyFileError(f"cannot read fleet key {path}: {exc.strerror or exc}") from None
    if owner_only and mode & 0o077:
        raise KeyFileError(
            f"fleet key {path} has mode {mode:04o}: others could join the fleet; "
            f"make it owner-only (chmod 600 {path}) or hand it over with systemd's "
            "LoadCredential="
        )
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"fleet key {path} holds {len(key)} bytes, need {MIN_KEY_BYTES}")
    return key


def fleet_key_path(robot: RobotConfig, environ: Mapping[str, str]) -> tuple[Path | None, bool]:
    """Where the fleet key is and whether it must be owner-only: the systemd credential
    ``net.key_credential`` when ``$CREDENTIALS_DIRECTORY`` holds it, else ``net.key_file``."""
    creds = environ.get("CREDENTIALS_DIRECTORY")
    if creds:
        path = Path(creds) / robot.net.key_credential
        if path.is_file():
            return path, False
    if robot.net.key_file is None:
        return None, True
    return robot.resolve(robot.net.key_file), True


@dataclass(frozen=True, slots=True)
class Limits:
    """Hard bounds on what a peer may make us allocate (``max_*``) and tell us (``bounds``:
    positions, resolutions and map sizes, the config's ``limits``)."""

    max_frame_bytes: int = 4 * 1024 * 1024
    max_entries: int = 64
    bounds: LimitsConfig = field(default_factory=LimitsConfig)

    @property
    def max_map_cells(self) -> int:
        return self.bounds.max_map_cells

    @classmethod
    def from_config(cls, robot: RobotConfig) -> Limits:
        return cls(robot.net.max_frame_bytes, robot.net.max_entries, robot.limits)


# --- bodies -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Challenge:
    """First frame of the listening side: the nonce the dialler's hello must echo."""

    nonce: bytes


@dataclass(frozen=True, slots=True)
class Hello:
    """First frame of the dialler: its per-boot session id and the listener's nonce."""

    session: bytes
    nonce: bytes


@dataclass(frozen=True, slots=True)
class State:
    """The small part of a cycle (§3.2.3): centre in the sender's map frame, pose and
    depart in its centre frame, and which map version it has."""

    seq: int
    center: tuple[float, float] | None
    pose: Pose2D | None
    depart: Pose2D | None
    map_version: int | None


@dataclass(frozen=True, eq=False, slots=True)
class CompressedMap:
    """An OccupancyGrid as it travels: zlib of the row-major int8 cells.

    Built once per map version by the sender (:func:`compress_map`) and sent to every peer.
    """

    version: int
    resolution: float
    origin: Pose2D
    width: int
    height: int
    zdata: bytes


Body = Challenge | Hello | State | CompressedMap | OccupancyGrid | MergeResult
"""What can be sealed (CompressedMap goes out) and opened (OccupancyGrid comes in)."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """An authenticated, validated frame. Stamps inside ``body`` are 0.0: the receiver
    sets its own clock."""

    sender: str
    recipient: str
    counter: int
    body: Challenge | Hello | State | OccupancyGrid | MergeResult

    @property
    def type(self) -> MsgType:
        return _TYPE_OF[type(self.body)]


_TYPE_OF: dict[type[Any], MsgType] = {
    Challenge: MsgType.CHALLENGE,
    Hello: MsgType.HELLO,
    State: MsgType.STATE,
    CompressedMap: MsgType.MAP,
    OccupancyGrid: MsgType.MAP,
    MergeResult: MsgType.MERGE,
}


def compress_map(grid: OccupancyGrid, level: int = 6) -> CompressedMap:
    """Compress a grid for sending (CPU work: call it off the event loop for big maps)."""
    data = np.ascontiguousarray(grid.data, dtype=np.int8)
    return CompressedMap(
        version=grid.version,
        resolution=grid.resolution,
        origin=grid.origin,
        width=grid.width,
        height=grid.height,
        zdata=zlib.compress(data.tobytes(), level),
    )


# --- encoding -----------------------------------------------------------------------------


def _pose(p: Pose2D | None) -> list[float] | None:
    return None if p is None else [float(p.x), float(p.y), float(p.theta)]


def _merge_wire(m: MergeResult) -> list[Any]:
    return [
        bool(m.accepted),
        {str(k): float(v) for k, v in m.rotations.items()},
        {str(k): float(v) for k, v in m.scores.items()},
        m.method,
        m.order,
        float(m.compute_ms),
        None if m.current is None else {str(k): float(v) for k, v in m.current.items()},
        m.depart_owner,
    ]


def _body_wire(body: Body) -> list[Any]:
    if isinstance(body, Challenge):
        return [body.nonce]
    if isinstance(body, Hello):
        return [body.session, body.nonce]
    if isinstance(body, State):
        center = None if body.center is None else [float(body.center[0]), float(body.center[1])]
        return [body.seq, center, _pose(body.pose), _pose(body.depart), body.map_version]
    if isinstance(body, CompressedMap):
        return [
            body.version,
            float(body.resolution),
            _pose(body.origin),
            body.width,
            body.height,
            "zlib",
            body.zdata,
        ]
    if isinstance(body, MergeResult):
        return _merge_wire(body)
    raise TypeError(f"cannot send {type(body).__name__}")


def _tag(key: bytes, payload: bytes | bytearray | memoryview) -> bytes:
    mac = hmac.new(key, _DOMAIN, hashlib.sha256)
    mac.update(payload)
    return mac.digest()


def encode_frame(
    key: bytes, sender: str, recipient: str, counter: int, body: Body, limits: Limits
) -> bytes:
    """One frame, ready for the socket.

    What the receiver would refuse is refused here, so that one bad value (a NaN pose, a
    map over the limit) costs that message, not the link: FrameTooLarge or InvalidMessage.
    """
    wire = _body_wire(body)
    if isinstance(body, State):
        _state_of(wire, limits)
    elif isinstance(body, MergeResult):
        _merge_of(wire, limits)
    elif isinstance(body, CompressedMap):
        _map_header(wire, limits)
    payload = msgpack.packb(
        [PROTOCOL_VERSION, int(_TYPE_OF[type(body)]), sender, recipient, counter, wire],
        use_bin_type=True,
    )
    size = len(payload) + TAG_BYTES
    if size > limits.max_frame_bytes:
        raise FrameTooLarge(f"{_TYPE_OF[type(body)].name} frame of {size} bytes exceeds limit")
    return b"".join((_LEN.pack(size), payload, _tag(key, payload)))


# --- framing ------------------------------------------------------------------------------


class FrameDecoder:
    """Splits a byte stream into frames (payload + tag), whatever the chunking.

    The length prefix is checked against ``max_frame`` as soon as its 4 bytes are in, before
    the frame is buffered. ``max_frame`` may change between frames: a connection accepts
    only a handshake-sized frame until it is authenticated. After an error the stream cannot
    be trusted: every later call raises too.
    """

    def __init__(self, limits: Limits, max_frame: int | None = None) -> None:
        self.max_frame = limits.max_frame_bytes if max_frame is None else max_frame
        self._buf = bytearray()
        self._need = 0  # size of the frame being collected, 0 while reading a prefix
        self._failed: WireError | None = None
        self.frames = 0
        """Complete frames returned so far."""

    @property
    def partial(self) -> int:
        """Bytes held that do not form a complete frame yet (0 between frames)."""
        return len(self._buf) + (LEN_BYTES if self._need else 0)

    def push(self, data: bytes | bytearray | memoryview) -> None:
        if self._failed is not None:
            raise ProtocolError(f"stream already rejected ({self._failed.reason})")
        self._buf += data

    def pop(self) -> bytes | None:
        """The next complete frame, or None until more bytes are pushed."""
        if self._failed is not None:
            raise ProtocolError(f"stream already rejected ({self._failed.reason})")
        try:
            if self._need == 0:
                if len(self._buf) < LEN_BYTES:
                    return None
                (size,) = _LEN.unpack_from(self._buf)
                if size > self.max_frame:
                    raise FrameTooLarge(f"frame of {size} bytes announced, limit {self.max_frame}")
                if size <= TAG_BYTES:
                    raise MalformedFrame(f"frame of {size} bytes cannot hold a tag")
                del self._buf[:LEN_BYTES]
                self._need = size
        except WireError as exc:
            self._failed = exc
            self._buf = bytearray()
            raise
        if len(self._buf) < self._need:
            return None
        frame = bytes(self._buf[: self._need])
        del self._buf[: self._need]
        self._need = 0
        self.frames += 1
        return frame

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Push ``data`` and pop every frame it completes."""
        self.push(data)
        out = []
        while (frame := self.pop()) is not None:
            out.append(frame)
        return out


# --- decoding and validation ---------------------------------------------------------------


def _int(v: Any, what: str, lo: int = 0, hi: int = 2**64 - 1) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise InvalidMessage(f"{what}: expected an integer in [{lo}, {hi}]")
    return v


def _float(v: Any, what: str, bound: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InvalidMessage(f"{what}: expected a number")
    try:
        f = float(v)
    except OverflowError:
        raise InvalidMessage(f"{what}: integer too large") from None
    if not math.isfinite(f) or abs(f) > bound:
        raise InvalidMessage(f"{what}: {f!r} is not finite or exceeds {bound:g}")
    return f


def _within(limits: Limits, check: Callable[..., None], *args: Any) -> None:
    """A robotd.limits check, its refusal as a wire error."""
    try:
        check(limits.bounds, *args)
    except OutOfBounds as exc:
        raise BeyondLimits(str(exc)) from None


def _name(v: Any, what: str) -> str:
    if not isinstance(v, str) or not _NAME.fullmatch(v):
        raise InvalidMessage(f"{what}: not a robot name")
    return v


def _text(v: Any, what: str) -> str:
    if not isinstance(v, str) or len(v) > MAX_TEXT or not _TEXT.fullmatch(v):
        raise InvalidMessage(f"{what}: expected printable text of at most {MAX_TEXT} chars")
    return v


def _bin(v: Any, what: str, size: int) -> bytes:
    if not isinstance(v, bytes) or len(v) != size:
        raise InvalidMessage(f"{what}: expected {size} bytes")
    return v


def _list(v: Any, what: str, size: int) -> list[Any]:
    if not isinstance(v, list) or len(v) != size:
        raise InvalidMessage(f"{what}: expected a list of {size}")
    return v


def _pose_of(v: Any, what: str, limits: Limits) -> Pose2D:
    x, y, th = _list(v, what, 3)
    theta = _float(th, f"{what}.theta", MAX_ANGLE)
    pose = Pose2D(_float(x, f"{what}.x", math.inf), _float(y, f"{what}.y", math.inf), theta)
    _within(limits, check_pose, what, pose)
    return Pose2D(pose.x, pose.y, wrap_angle(theta))


def _angles(v: Any, what: str, limits: Limits, bound: float = MAX_ANGLE) -> dict[str, float]:
    if not isinstance(v, dict) or len(v) > limits.max_entries:
        raise InvalidMessage(f"{what}: expected a map of at most {limits.max_entries} entries")
    return {_name(k, f"{what} key"): _float(a, f"{what}[{k}]", bound) for k, a in v.items()}


def _state_of(v: Any, limits: Limits) -> State:
    seq, center, pose, depart, map_version = _list(v, "state", 5)
    c = None
    if center is not None:
        cx, cy = _list(center, "state.center", 2)
        c = (_float(cx, "state.center.x", math.inf), _float(cy, "state.center.y", math.inf))
        _within(limits, check_position, "state.center", *c)
    return State(
        seq=_int(seq, "state.seq"),
        center=c,
        pose=None if pose is None else _pose_of(pose, "state.pose", limits),
        depart=None if depart is None else _pose_of(depart, "state.depart", limits),
        map_version=None if map_version is None else _int(map_version, "state.map_version"),
    )


@dataclass(frozen=True, slots=True)
class _MapHeader:
    version: int
    resolution: float
    origin: Pose2D
    width: int
    height: int
    zdata: bytes


def _map_header(v: Any, limits: Limits) -> _MapHeader:
    version, resolution, origin, width, height, codec, zdata = _list(v, "map", 7)
    w = _int(width, "map.width", 1, limits.max_map_cells)
    h = _int(height, "map.height", 1, limits.max_map_cells)
    res = _float(resolution, "map.resolution", math.inf)
    pose = _pose_of(origin, "map.origin", limits)
    _within(limits, check_map_header, "map", res, pose, w, h)
    if codec != "zlib":
        raise InvalidMessage("map.codec: only zlib is known")
    if not isinstance(zdata, bytes):
        raise InvalidMessage("map.data: expected bytes")
    return _MapHeader(_int(version, "map.version"), res, pose, w, h, zdata)


def _map_of(v: Any, limits: Limits) -> OccupancyGrid:
    head = _map_header(v, limits)
    w, h, zdata = head.width, head.height, head.zdata
    cells = w * h
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(zdata, cells)
    except zlib.error as exc:
        raise InvalidMessage(f"map.data: {exc}") from None
    if len(raw) != cells or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
        raise InvalidMessage(f"map.data does not inflate to exactly {w}×{h} cells")
    data: Int8Array = np.frombuffer(raw, dtype=np.int8).reshape(h, w)
    if data.min() < -1 or data.max() > 100:
        raise InvalidMessage("map.data: cells outside -1..100")
    return OccupancyGrid(
        stamp=0.0, resolution=head.resolution, origin=head.origin, data=data, version=head.version
    )


def _merge_of(v: Any, limits: Limits) -> MergeResult:
    accepted, rotations, scores, method, order, compute_ms, current, owner = _list(v, "merge", 8)
    if not isinstance(accepted, bool):
        raise InvalidMessage("merge.accepted: expected a boolean")
    ms = _float(compute_ms, "merge.compute_ms", MAX_SCORE)
    if ms < 0.0:
        raise InvalidMessage("merge.compute_ms must not be negative")
    return MergeResult(
        stamp=0.0,
        accepted=accepted,
        rotations=_angles(rotations, "merge.rotations", limits),
        scores=_angles(scores, "merge.scores", limits, MAX_SCORE),
        method=_text(method, "merge.method"),
        order=_text(order, "merge.order"),
        compute_ms=ms,
        current=None if current is None else _angles(current, "merge.current", limits),
        depart_owner=None if owner is None else _name(owner, "merge.depart_owner"),
    )


def _no_ext(code: int, data: bytes) -> Any:
    raise InvalidMessage("msgpack extension types are not used")


def open_frame(key: bytes, frame: bytes, limits: Limits) -> Envelope:
    """Authenticate, parse and validate one frame (as returned by FrameDecoder)."""
    if len(frame) <= TAG_BYTES:
        raise MalformedFrame("frame too short")
    payload, tag = memoryview(frame)[:-TAG_BYTES], frame[-TAG_BYTES:]
    if not hmac.compare_digest(_tag(key, payload), tag):
        raise BadMac("authentication tag does not match (wrong fleet key or forged frame)")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=_no_ext,
            max_str_len=4 * MAX_TEXT,
            max_bin_len=limits.max_frame_bytes,
            max_array_len=max(16, limits.max_entries),
            max_map_len=limits.max_entries,
            max_ext_len=0,
        )
    except InvalidMessage:
        raise
    except _UNPACK_ERRORS as exc:
        raise MalformedFrame(f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, list) or len(obj) != 6:
        raise MalformedFrame("envelope: expected a list of 6")
    version, mtype, sender, recipient, counter, body = obj
    if version != PROTOCOL_VERSION or isinstance(version, bool):
        raise UnsupportedVersion(f"protocol version {version!r}, we speak {PROTOCOL_VERSION}")
    sender = _name(sender, "sender")
    if not isinstance(recipient, str) or (recipient and not _NAME.fullmatch(recipient)):
        raise InvalidMessage("recipient: not a robot name")
    counter = _int(counter, "counter")
    if mtype == MsgType.CHALLENGE:
        (nonce,) = _list(body, "challenge", 1)
        return Envelope(sender, recipient, counter, Challenge(_bin(nonce, "nonce", NONCE_BYTES)))
    if mtype == MsgType.HELLO:
        session, nonce = _list(body, "hello", 2)
        hello = Hello(_bin(session, "session", SESSION_BYTES), _bin(nonce, "nonce", NONCE_BYTES))
        return Envelope(sender, recipient, counter, hello)
    if mtype == MsgType.STATE:
        return Envelope(sender, recipient, counter, _state_of(body, limits))
    if mtype == MsgType.MAP:
        return Envelope(sender, recipient, counter, _map_of(body, limits))
    if mtype == MsgType.MERGE:
        return Envelope(sender, recipient, counter, _merge_of(body, limits))
    raise InvalidMessage(f"unknown message type {mtype!r}")


# --- the two ends of a connection ------------------------------------------------------------


class InboundSession:
    """The listening end of one connection: it receives a peer's data.

    Sends a challenge; then expects a hello from a known peer echoing the nonce and
    addressed to us; then only STATE/MAP/MERGE frames from that peer, each with a counter
    above the previous one.
    """

    def __init__(
        self, key: bytes, me: str, peers: frozenset[str], nonce: bytes, limits: Limits
    ) -> None:
        if len(nonce) != NONCE_BYTES:
            raise ValueError(f"nonce must be {NONCE_BYTES} bytes")
        self.key, self.me, self.peers, self.nonce, self.limits = key, me, peers, nonce, limits
        self.decoder = FrameDecoder(limits, HANDSHAKE_FRAME_BYTES)
        self.peer: str | None = None
        self.session: bytes | None = None
        self._counter = -1

    def challenge(self) -> bytes:
        return encode_frame(self.key, self.me, "", 0, Challenge(self.nonce), self.limits)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Envelope]:
        """Bytes in, accepted envelopes out (raises WireError on the first bad frame)."""
        self.decoder.push(data)
        out = []
        while (frame := self.decoder.pop()) is not None:
            out.append(self.open(frame))  # one at a time: the hello lifts the size limit
        return out

    def open(self, frame: bytes) -> Envelope:
        """Authenticate and check one frame against the session state."""
        env = open_frame(self.key, frame, self.limits)
        if env.recipient != self.me:
            raise ProtocolError(f"frame addressed to {env.recipient!r}, not to us")
        if env.counter <= self._counter:
            raise ReplayError(f"counter {env.counter} after {self._counter}")
        if self.peer is None:
            if not isinstance(env.body, Hello):
                raise ProtocolError(f"expected hello, got {env.type.name}")
            if env.sender not in self.peers:
                raise ProtocolError(f"{env.sender!r} is not a configured peer")
            if not hmac.compare_digest(env.body.nonce, self.nonce):
                raise ReplayError("hello does not answer this connection's challenge")
            self.peer, self.session = env.sender, env.body.session
            self.decoder.max_frame = self.limits.max_frame_bytes
        else:
            if env.sender != self.peer:
                raise ProtocolError(f"frame from {env.sender!r} on {self.peer!r}'s link")
            if isinstance(env.body, Challenge | Hello):
                raise ProtocolError(f"unexpected {env.type.name} after the handshake")
        self._counter = env.counter
        return env


class OutboundSession:
    """The dialling end of one connection: it sends our data to ``peer``.

    Waits for the peer's challenge, answers with a hello, then seals frames with an
    increasing counter.
    """

    def __init__(self, key: bytes, me: str, peer: str, session: bytes, limits: Limits) -> None:
        if len(session) != SESSION_BYTES:
            raise ValueError(f"session id must be {SESSION_BYTES} bytes")
        self.key, self.me, self.peer, self.session, self.limits = key, me, peer, session, limits
        self.decoder = FrameDecoder(limits, HANDSHAKE_FRAME_BYTES)  # only a challenge comes
        self.ready = False
        self._counter = 0

    def feed(self, data: bytes | bytearray | memoryview) -> bytes | None:
        """Bytes from the peer; returns our hello once its challenge is in. The peer sends
        nothing else, so any further frame is a protocol error."""
        frames = self.decoder.feed(data)
        hello = None
        for frame in frames:
            env = open_frame(self.key, frame, self.limits)
            if self.ready or not isinstance(env.body, Challenge):
                raise ProtocolError(f"unexpected {env.type.name} from the listening side")
            if env.sender != self.peer:
                raise ProtocolError(f"dialled {self.peer!r} but {env.sender!r} answered")
            self.ready = True
            hello = encode_frame(
                self.key, self.me, self.peer, 0, Hello(self.session, env.body.nonce), self.limits
            )
        return hello

    def seal(self, body: State | CompressedMap | MergeResult) -> bytes:
        if not self.ready:
            raise ProtocolError("no challenge received yet")
        self._counter += 1
        return encode_frame(self.key, self.me, self.peer, self._counter, body, self.limits)
