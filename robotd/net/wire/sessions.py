"""The two ends of a peer connection and of an operator connection: state machines fed
with bytes, which seal and open frames (:mod:`robotd.net.wire.framing`)."""

from __future__ import annotations

import hashlib
import hmac

from robotd.messages import MergeResult
from robotd.net.wire.base import (
    HANDSHAKE_FRAME_BYTES,
    NONCE_BYTES,
    SESSION_BYTES,
    BadMac,
    Limits,
    ProtocolError,
    ReplayError,
)
from robotd.net.wire.framing import Envelope, FrameDecoder, encode_frame, open_frame
from robotd.net.wire.operator_bodies import (
    COMMANDS,
    ROBOT_MESSAGES,
    Ack,
    OperatorCommand,
    Report,
    ScanReport,
    Welcome,
)
from robotd.net.wire.peer_bodies import Challenge, CompressedMap, Hello, State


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

    def seal(self, body: OperatorCommand) -> bytes:
        if self._link_key is None:
            raise ProtocolError("no challenge received yet")
        self._counter_out += 1
        return encode_frame(
            self._link_key, self.me, self.robot, self._counter_out, body, self.limits
        )
