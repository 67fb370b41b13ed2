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

from robotd.arrays import Int8Array
from robotd.config import RobotConfig
from robotd.frames import Pose2D, wrap_angle
from robotd.limits import LimitsConfig, OutOfBounds, check_map_header, check_pose, check_position
from robotd.messages import MergeResult, OccupancyGrid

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
    # The operator link (robot <-> station, see "the operator link" below).
    WELCOME = 5
    REPORT = 6
    SCAN = 7
    ACK = 8
    SUBSCRIBE = 9
    CENTER_CMD = 10
    GOAL_CMD = 11
    STOP_CMD = 12
    TELEOP_CMD = 13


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


# --- bodies of the operator link ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Welcome:
    """The robot's first frame on the link's key: it echoes the station's nonce (its hello's
    ``session``), which proves the robot holds the operator's key, now."""

    nonce: bytes


@dataclass(frozen=True, slots=True)
class PeerLink:
    """A robot's view of one peer: seconds since its last state (None: never heard)."""

    age_s: float | None
    connected: bool


@dataclass(frozen=True, slots=True)
class Mission:
    """The planner's progress: plan goals reached of total, done, and why it gave up."""

    reached: int
    total: int
    completed: bool
    gave_up: str = ""


@dataclass(frozen=True, slots=True)
class Report:
    """What a robot tells the station every ``operator.status_period_s``.

    ``center`` is in the robot's map frame, ``pose`` is base_link in the map frame,
    ``depart`` the depart point in the centre frame (§3.2, Fig. 3.10); ``d`` and ``theta``
    its place on its circle (eqs. 3.1-3.2), None while unknown. ``merge_current`` is the
    merge in use (each merged peer's rotation into our centre frame, radians).
    """

    seq: int
    nav_state: str
    d: float | None
    theta: float | None
    goal_id: int
    reason: str
    center: tuple[float, float] | None
    pose: Pose2D | None
    depart: Pose2D | None
    slam_updates: int
    slam_dropped: int
    map_version: int | None
    merge_current: dict[str, float] | None
    merges_tried: int
    merge_accepted: bool | None
    depart_owner: str | None
    mission: Mission | None
    peers: dict[str, PeerLink]
    faults: tuple[str, ...]
    teleop: bool


@dataclass(frozen=True, eq=False, slots=True)
class ScanReport:
    """A lidar revolution for display: ranges in millimetres (0: no return), spread evenly
    from ``start_angle`` to ``end_angle`` (base_link, radians) as Foxglove draws them."""

    seq: int
    start_angle: float
    end_angle: float
    range_max: float
    ranges_mm: bytes
    """uint16 little-endian, one per sample."""


@dataclass(frozen=True, slots=True)
class Ack:
    """The robot's answer to the command numbered ``seq``: done, or refused and why."""

    seq: int
    ok: bool
    error: str = ""


@dataclass(frozen=True, slots=True)
class Subscribe:
    """What the station wants beyond the reports: maps (each new version) and scans."""

    seq: int
    maps: bool
    scans: bool


@dataclass(frozen=True, slots=True)
class CenterCommand:
    """Set the scene centre, in the robot's map frame (the report's clicked point)."""

    seq: int
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class GoalCommand:
    """Go to (d, θ) about the centre (§3.2.1); θ in radians from the depart point."""

    seq: int
    d: float
    theta: float
    speed: float | None = None
    direction: int = 0


@dataclass(frozen=True, slots=True)
class StopCommand:
    """Drop the goal and the plan, stop teleoperation, hold still."""

    seq: int


@dataclass(frozen=True, slots=True)
class TeleopCommand:
    """Body velocities from the operator's teleop panel (the mux's TELEOP slot)."""

    seq: int
    v: float
    omega: float


Command = Subscribe | CenterCommand | GoalCommand | StopCommand | TeleopCommand
"""What a station sends a robot after its hello."""
RobotMessage = Welcome | Report | ScanReport | OccupancyGrid | Ack
"""What a robot sends a station (a map goes out as a CompressedMap)."""


Body = (
    Challenge
    | Hello
    | State
    | CompressedMap
    | OccupancyGrid
    | MergeResult
    | Welcome
    | Report
    | ScanReport
    | Ack
    | Command
)
"""What can be sealed (CompressedMap goes out) and opened (OccupancyGrid comes in)."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """An authenticated, validated frame. Stamps inside ``body`` are 0.0: the receiver
    sets its own clock."""

    sender: str
    recipient: str
    counter: int
    body: Challenge | Hello | State | OccupancyGrid | MergeResult | RobotMessage | Command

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
    Welcome: MsgType.WELCOME,
    Report: MsgType.REPORT,
    ScanReport: MsgType.SCAN,
    Ack: MsgType.ACK,
    Subscribe: MsgType.SUBSCRIBE,
    CenterCommand: MsgType.CENTER_CMD,
    GoalCommand: MsgType.GOAL_CMD,
    StopCommand: MsgType.STOP_CMD,
    TeleopCommand: MsgType.TELEOP_CMD,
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
    operator = _operator_wire(body)
    if operator is not None:
        return operator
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
    elif _TYPE_OF[type(body)] in _OPERATOR_DECODERS:
        _OPERATOR_DECODERS[_TYPE_OF[type(body)]](wire, limits)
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
    decode = _OPERATOR_DECODERS.get(mtype) if isinstance(mtype, int) else None
    if decode is not None:
        return Envelope(sender, recipient, counter, decode(body, limits))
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


# --- the operator link ------------------------------------------------------------------------
#
# A station (robotd/station/, the operator's computer) dials a robot's operator port and
# speaks this protocol on the same framing as the peers, with its own key: each robot's
# config names the operators it accepts (``net.operators``) and the file holding each one's
# key. The handshake binds every later frame to this one connection:
#
#   robot   -> station  CHALLENGE(nonce_r)          sealed with OPERATOR_CHALLENGE_KEY (public)
#   station -> robot    HELLO(nonce_s, nonce_r)     sealed with operator_hello_key(K)
#   robot   -> station  WELCOME(nonce_s)            sealed with the link key
#   then both ways      SUBSCRIBE/commands, REPORT/SCAN/MAP/ACK, all with the link key
#
# where the link key is operator_link_key(K, nonce_r, nonce_s): a frame recorded on another
# connection (or sent with the fleet key) fails its tag here. A station without a key the
# robot knows cannot produce the hello, so it gets no frame but the challenge and moves
# nothing; a robot without the station's key cannot produce the welcome.

OPERATOR_CHALLENGE_KEY = b"robotd-operator-challenge"
"""Seals the robot's challenge. Not a secret: a challenge carries only a fresh nonce, and the
robot proves who it is with its welcome, sealed with the link's key."""
MAX_SCAN_SAMPLES = 8192
MAX_FAULTS = 16
MAX_SPEED = 10.0
"""Largest |v| (m/s) or |ω| (rad/s) a teleop or goal frame may carry: garbage beyond; the
robot clamps what it accepts to its base's own limits."""
ROBOT_MESSAGES = frozenset(
    {MsgType.WELCOME, MsgType.REPORT, MsgType.SCAN, MsgType.MAP, MsgType.ACK}
)
COMMANDS = frozenset(
    {
        MsgType.SUBSCRIBE,
        MsgType.CENTER_CMD,
        MsgType.GOAL_CMD,
        MsgType.STOP_CMD,
        MsgType.TELEOP_CMD,
    }
)


def operator_hello_key(key: bytes) -> bytes:
    """The key a station seals its hello with (derived: no frame uses an operator's key
    itself, so no other protocol's frame can be replayed as one of these)."""
    return hmac.new(key, b"robotd-operator-hello", hashlib.sha256).digest()


def operator_link_key(key: bytes, robot_nonce: bytes, station_nonce: bytes) -> bytes:
    """The key of one operator connection, from both ends' fresh nonces."""
    mac = hmac.new(key, b"robotd-operator-link\x00", hashlib.sha256)
    mac.update(robot_nonce)
    mac.update(station_nonce)
    return mac.digest()


def _opt_float(v: Any, what: str, bound: float) -> float | None:
    return None if v is None else _float(v, what, bound)


def _bool(v: Any, what: str) -> bool:
    if not isinstance(v, bool):
        raise InvalidMessage(f"{what}: expected a boolean")
    return v


def _opt_pose(p: Any, what: str, limits: Limits) -> Pose2D | None:
    return None if p is None else _pose_of(p, what, limits)


def _xy(v: Any, what: str, limits: Limits) -> tuple[float, float]:
    x, y = _list(v, what, 2)
    bound = limits.bounds.max_coord_m
    xy = (_float(x, f"{what}.x", bound), _float(y, f"{what}.y", bound))
    _within(limits, check_position, what, *xy)
    return xy


def _report_wire(r: Report) -> list[Any]:
    mission = (
        None
        if r.mission is None
        else [r.mission.reached, r.mission.total, r.mission.completed, r.mission.gave_up]
    )
    return [
        r.seq,
        [r.nav_state, r.d, r.theta, r.goal_id, r.reason],
        [
            None if r.center is None else [float(r.center[0]), float(r.center[1])],
            _pose(r.pose),
            _pose(r.depart),
        ],
        [r.slam_updates, r.slam_dropped, r.map_version],
        [
            None
            if r.merge_current is None
            else {str(k): float(v) for k, v in r.merge_current.items()},
            r.merges_tried,
            r.merge_accepted,
            r.depart_owner,
        ],
        mission,
        {name: [link.age_s, link.connected] for name, link in r.peers.items()},
        list(r.faults),
        r.teleop,
    ]


def _report_of(v: Any, limits: Limits) -> Report:
    seq, nav, where, slam, merge, mission, peers, faults, teleop = _list(v, "report", 9)
    state, d, theta, goal_id, reason = _list(nav, "report.nav", 5)
    center, pose, depart = _list(where, "report.frames", 3)
    updates, dropped, map_version = _list(slam, "report.slam", 3)
    current, tried, accepted, owner = _list(merge, "report.merge", 4)
    m = None
    if mission is not None:
        reached, total, completed, gave_up = _list(mission, "report.mission", 4)
        m = Mission(
            _int(reached, "report.mission.reached"),
            _int(total, "report.mission.total"),
            _bool(completed, "report.mission.completed"),
            _text(gave_up, "report.mission.gave_up"),
        )
    if not isinstance(peers, dict) or len(peers) > limits.max_entries:
        raise InvalidMessage(f"report.peers: at most {limits.max_entries} entries")
    links = {}
    for name, link in peers.items():
        age, connected = _list(link, "report.peers[]", 2)
        links[_name(name, "report.peers key")] = PeerLink(
            _opt_float(age, "report.peers[].age_s", 1.0e9), _bool(connected, "report.peers[]")
        )
    if not isinstance(faults, list) or len(faults) > MAX_FAULTS:
        raise InvalidMessage(f"report.faults: a list of at most {MAX_FAULTS}")
    if accepted is not None:
        _bool(accepted, "report.merge.accepted")
    return Report(
        seq=_int(seq, "report.seq"),
        nav_state=_text(state, "report.nav.state"),
        d=_opt_float(d, "report.nav.d", limits.bounds.max_coord_m),
        theta=_opt_float(theta, "report.nav.theta", 1.0e3),
        goal_id=_int(goal_id, "report.nav.goal_id"),
        reason=_text(reason, "report.nav.reason"),
        center=None if center is None else _xy(center, "report.center", limits),
        pose=_opt_pose(pose, "report.pose", limits),
        depart=_opt_pose(depart, "report.depart", limits),
        slam_updates=_int(updates, "report.slam.updates"),
        slam_dropped=_int(dropped, "report.slam.dropped"),
        map_version=None if map_version is None else _int(map_version, "report.map_version"),
        merge_current=None if current is None else _angles(current, "report.merge", limits),
        merges_tried=_int(tried, "report.merge.tried"),
        merge_accepted=accepted,
        depart_owner=None if owner is None else _name(owner, "report.merge.depart_owner"),
        mission=m,
        peers=links,
        faults=tuple(_text(f, "report.faults[]") for f in faults),
        teleop=_bool(teleop, "report.teleop"),
    )


def _scan_of(v: Any, limits: Limits) -> ScanReport:
    seq, start, end, range_max, ranges = _list(v, "scan", 5)
    if not isinstance(ranges, bytes) or len(ranges) % 2 or len(ranges) > 2 * MAX_SCAN_SAMPLES:
        raise InvalidMessage(f"scan.ranges: uint16 samples, at most {MAX_SCAN_SAMPLES}")
    top = _float(range_max, "scan.range_max", 1.0e3)
    if top <= 0.0:
        raise InvalidMessage("scan.range_max must be positive")
    return ScanReport(
        _int(seq, "scan.seq"),
        _float(start, "scan.start_angle", 1.0e3),
        _float(end, "scan.end_angle", 1.0e3),
        top,
        ranges,
    )


def _ack_of(v: Any, limits: Limits) -> Ack:
    seq, ok, error = _list(v, "ack", 3)
    return Ack(_int(seq, "ack.seq"), _bool(ok, "ack.ok"), _text(error, "ack.error"))


def _welcome_of(v: Any, limits: Limits) -> Welcome:
    (nonce,) = _list(v, "welcome", 1)
    return Welcome(_bin(nonce, "welcome.nonce", SESSION_BYTES))


def _subscribe_of(v: Any, limits: Limits) -> Subscribe:
    seq, maps, scans = _list(v, "subscribe", 3)
    return Subscribe(
        _int(seq, "subscribe.seq"), _bool(maps, "subscribe.maps"), _bool(scans, "subscribe.scans")
    )


def _center_of(v: Any, limits: Limits) -> CenterCommand:
    seq, x, y = _list(v, "center", 3)
    return CenterCommand(_int(seq, "center.seq"), *_xy([x, y], "center", limits))


def _goal_of(v: Any, limits: Limits) -> GoalCommand:
    seq, d, theta, speed, direction = _list(v, "goal", 5)
    return GoalCommand(
        _int(seq, "goal.seq"),
        _float(d, "goal.d", limits.bounds.max_coord_m),  # the robot checks its own reach
        _float(theta, "goal.theta", 1.0e3),
        _opt_float(speed, "goal.speed", MAX_SPEED),
        _int(direction, "goal.direction", -1, 1),
    )


def _stop_of(v: Any, limits: Limits) -> StopCommand:
    (seq,) = _list(v, "stop", 1)
    return StopCommand(_int(seq, "stop.seq"))


def _teleop_of(v: Any, limits: Limits) -> TeleopCommand:
    seq, lin, ang = _list(v, "teleop", 3)
    return TeleopCommand(
        _int(seq, "teleop.seq"),
        _float(lin, "teleop.v", MAX_SPEED),
        _float(ang, "teleop.omega", MAX_SPEED),
    )


_OPERATOR_DECODERS: dict[int, Any] = {
    MsgType.WELCOME: _welcome_of,
    MsgType.REPORT: _report_of,
    MsgType.SCAN: _scan_of,
    MsgType.ACK: _ack_of,
    MsgType.SUBSCRIBE: _subscribe_of,
    MsgType.CENTER_CMD: _center_of,
    MsgType.GOAL_CMD: _goal_of,
    MsgType.STOP_CMD: _stop_of,
    MsgType.TELEOP_CMD: _teleop_of,
}
"""Validators of the operator link's bodies, by type: the wire form in, the body out."""


def _operator_wire(body: object) -> list[Any] | None:
    """The wire form of an operator link body, or None for another body."""
    if isinstance(body, Welcome):
        return [body.nonce]
    if isinstance(body, Report):
        return _report_wire(body)
    if isinstance(body, ScanReport):
        return [body.seq, body.start_angle, body.end_angle, body.range_max, body.ranges_mm]
    if isinstance(body, Ack):
        return [body.seq, body.ok, body.error]
    if isinstance(body, Subscribe):
        return [body.seq, body.maps, body.scans]
    if isinstance(body, CenterCommand):
        return [body.seq, body.x, body.y]
    if isinstance(body, GoalCommand):
        return [body.seq, body.d, body.theta, body.speed, body.direction]
    if isinstance(body, StopCommand):
        return [body.seq]
    if isinstance(body, TeleopCommand):
        return [body.seq, body.v, body.omega]
    return None


class OperatorInbound:
    """The robot's end of one operator connection (see "the operator link" above).

    ``operators`` maps each accepted operator's name to its key. Sends a challenge; then
    expects a hello sealed with one of their hello keys, from that operator, answering the
    challenge; then only commands from that operator with increasing counters.
    """

    def __init__(self, operators: dict[str, bytes], me: str, nonce: bytes, limits: Limits) -> None:
        if len(nonce) != NONCE_BYTES:
            raise ValueError(f"nonce must be {NONCE_BYTES} bytes")
        self.me, self.nonce, self.limits = me, nonce, limits
        self._keys = dict(operators)
        self._hello_keys = {name: operator_hello_key(k) for name, k in operators.items()}
        self.decoder = FrameDecoder(limits, HANDSHAKE_FRAME_BYTES)
        self.operator: str | None = None
        self.station_nonce: bytes | None = None
        self._link_key = b""
        self._counter_in = -1
        self._counter_out = 0

    def challenge(self) -> bytes:
        return encode_frame(
            OPERATOR_CHALLENGE_KEY, self.me, "", 0, Challenge(self.nonce), self.limits
        )

    def feed(self, data: bytes | bytearray | memoryview) -> list[Envelope]:
        """Bytes in, accepted envelopes out (the hello first); raises WireError."""
        self.decoder.push(data)
        out = []
        while (frame := self.decoder.pop()) is not None:
            out.append(self.open(frame))
        return out

    def open(self, frame: bytes) -> Envelope:
        if self.operator is None:
            return self._hello(frame)
        env = open_frame(self._link_key, frame, self.limits)
        if env.sender != self.operator or env.recipient != self.me:
            raise ProtocolError(f"frame from {env.sender!r} to {env.recipient!r} on this link")
        if env.counter <= self._counter_in:
            raise ReplayError(f"counter {env.counter} after {self._counter_in}")
        if env.type not in COMMANDS:
            raise ProtocolError(f"unexpected {env.type.name} from an operator")
        self._counter_in = env.counter
        return env

    def _hello(self, frame: bytes) -> Envelope:
        for name, key in self._hello_keys.items():
            try:
                env = open_frame(key, frame, self.limits)
            except BadMac:
                continue
            if not isinstance(env.body, Hello) or env.sender != name or env.recipient != self.me:
                raise ProtocolError("expected a hello from the operator, to us")
            if not hmac.compare_digest(env.body.nonce, self.nonce):
                raise ReplayError("hello does not answer this connection's challenge")
            self.operator, self.station_nonce = name, env.body.session
            self._link_key = operator_link_key(self._keys[name], self.nonce, env.body.session)
            self._counter_in = env.counter
            self.decoder.max_frame = self.limits.max_frame_bytes
            return env
        raise BadMac("hello not sealed with the key of an operator this robot accepts")

    def welcome(self) -> bytes:
        assert self.station_nonce is not None
        return self.seal(Welcome(self.station_nonce))

    def seal(self, body: Welcome | Report | ScanReport | CompressedMap | Ack) -> bytes:
        if self.operator is None:
            raise ProtocolError("no operator authenticated yet")
        self._counter_out += 1
        return encode_frame(
            self._link_key, self.me, self.operator, self._counter_out, body, self.limits
        )


class OperatorOutbound:
    """The station's end of one connection to ``robot``, as operator ``me`` with ``key``.

    ``feed`` returns the hello to send once the robot's challenge is in, and the robot's
    frames once its welcome proved it holds the key (``ready``); commands may be sealed as
    soon as the hello went out.
    """

    def __init__(self, key: bytes, me: str, robot: str, nonce: bytes, limits: Limits) -> None:
        if len(nonce) != SESSION_BYTES:
            raise ValueError(f"nonce must be {SESSION_BYTES} bytes")
        self.key, self.me, self.robot, self.nonce, self.limits = key, me, robot, nonce, limits
        self.decoder = FrameDecoder(limits, HANDSHAKE_FRAME_BYTES)
        self.ready = False
        self._link_key: bytes | None = None
        self._counter_in = 0
        self._counter_out = 0

    def feed(self, data: bytes | bytearray | memoryview) -> tuple[bytes | None, list[Envelope]]:
        self.decoder.push(data)
        hello = None
        out = []
        while (frame := self.decoder.pop()) is not None:
            if self._link_key is None:
                hello = self._challenge(frame)
                continue
            env = open_frame(self._link_key, frame, self.limits)
            if env.sender != self.robot or env.recipient != self.me:
                raise ProtocolError(f"frame from {env.sender!r} to {env.recipient!r}")
            if env.counter <= self._counter_in:
                raise ReplayError(f"counter {env.counter} after {self._counter_in}")
            self._counter_in = env.counter
            if not self.ready:
                if not isinstance(env.body, Welcome):
                    raise ProtocolError(f"expected a welcome, got {env.type.name}")
                if not hmac.compare_digest(env.body.nonce, self.nonce):
                    raise ReplayError("welcome does not answer our hello")
                self.ready = True
                self.decoder.max_frame = self.limits.max_frame_bytes
                continue
            if env.type not in ROBOT_MESSAGES or isinstance(env.body, Welcome):
                raise ProtocolError(f"unexpected {env.type.name} from a robot")
            out.append(env)
        return hello, out

    def _challenge(self, frame: bytes) -> bytes:
        env = open_frame(OPERATOR_CHALLENGE_KEY, frame, self.limits)
        if not isinstance(env.body, Challenge):
            raise ProtocolError(f"expected a challenge, got {env.type.name}")
        if env.sender != self.robot:
            raise ProtocolError(f"dialled {self.robot!r} but {env.sender!r} answered")
        self._link_key = operator_link_key(self.key, env.body.nonce, self.nonce)
        hello = Hello(self.nonce, env.body.nonce)
        return encode_frame(
            operator_hello_key(self.key), self.me, self.robot, 0, hello, self.limits
        )

    def seal(self, body: Command) -> bytes:
        if self._link_key is None:
            raise ProtocolError("no challenge received yet")
        self._counter_out += 1
        return encode_frame(
            self._link_key, self.me, self.robot, self._counter_out, body, self.limits
        )
