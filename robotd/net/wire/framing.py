"""Frames: sealing a body (:func:`encode_frame`), splitting a stream (:class:`FrameDecoder`)
and authenticating, parsing and validating one frame (:func:`open_frame`)."""

from __future__ import annotations

import hashlib
import hmac
import struct
from dataclasses import dataclass
from typing import Any

import msgpack

from robotd.messages import MergeResult, OccupancyGrid
from robotd.net.wire.base import (
    _NAME,
    LEN_BYTES,
    MAX_TEXT,
    NONCE_BYTES,
    PROTOCOL_VERSION,
    SESSION_BYTES,
    TAG_BYTES,
    BadMac,
    FrameTooLarge,
    InvalidMessage,
    Limits,
    MalformedFrame,
    MsgType,
    ProtocolError,
    UnsupportedVersion,
    WireError,
    _bin,
    _int,
    _list,
    _name,
)
from robotd.net.wire.operator_bodies import (
    _OPERATOR_DECODERS,
    Ack,
    CenterCommand,
    GoalCommand,
    OperatorCommand,
    Report,
    RobotMessage,
    ScanReport,
    StopCommand,
    Subscribe,
    TeleopCommand,
    Welcome,
    _operator_wire,
)
from robotd.net.wire.peer_bodies import (
    Challenge,
    CompressedMap,
    Hello,
    State,
    _map_header,
    _map_of,
    _merge_of,
    _state_of,
    peer_wire,
)

_DOMAIN = b"robotd-net\x00"
_LEN = struct.Struct(">I")
_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, msgpack.UnpackException)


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
    | OperatorCommand
)
"""What can be sealed (CompressedMap goes out) and opened (OccupancyGrid comes in)."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """An authenticated, validated frame. Stamps inside ``body`` are 0.0: the receiver
    sets its own clock."""

    sender: str
    recipient: str
    counter: int
    body: Challenge | Hello | State | OccupancyGrid | MergeResult | RobotMessage | OperatorCommand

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


def _body_wire(body: Body) -> list[Any]:
    if isinstance(body, Challenge):
        return [body.nonce]
    if isinstance(body, Hello):
        return [body.session, body.nonce]
    wire = peer_wire(body)
    if wire is None:
        wire = _operator_wire(body)
    if wire is None:
        raise TypeError(f"cannot send {type(body).__name__}")
    return wire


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
