"""The peer wire format: round trips, limits, authentication, replay and hostile bytes."""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robotd.config import parse_config
from robotd.frames import Pose2D
from robotd.limits import LimitsConfig
from robotd.messages import MergeResult, OccupancyGrid
from robotd.net.wire.base import (
    HANDSHAKE_FRAME_BYTES,
    TAG_BYTES,
    BadMac,
    BeyondLimits,
    FrameTooLarge,
    InvalidMessage,
    KeyFileError,
    Limits,
    MalformedFrame,
    MsgType,
    ProtocolError,
    ReplayError,
    UnsupportedVersion,
    WireError,
    fleet_key_path,
    load_key,
)
from robotd.net.wire.framing import FrameDecoder, _tag
from robotd.net.wire.peer_bodies import CompressedMap, State, compress_map, compressed
from robotd.net.wire.sessions import InboundSession, OutboundSession

KEY = b"0123456789abcdef0123456789abcdef"
LIMITS = Limits(
    max_frame_bytes=256 * 1024, max_entries=8, bounds=LimitsConfig(max_map_cells=300 * 300)
)
NONCE = bytes(range(16))
SESSION = bytes(range(16, 32))


def grid(h: int = 60, w: int = 80, version: int = 3) -> OccupancyGrid:
    data = np.full((h, w), -1, dtype=np.int8)
    data[10:50, 10:70] = 0
    data[10, 10:70] = 100
    data[30, 40] = 55
    return OccupancyGrid(0.0, 0.05, Pose2D(-2.0, -1.5, 0.25), data, version)


def merge() -> MergeResult:
    return MergeResult(
        stamp=0.0,
        accepted=True,
        rotations={"nevers": 1.25},
        scores={"nevers": 0.71},
        method="similarity",
        order="lyon+nevers",
        compute_ms=42.0,
        current={"nevers": 1.25},
        depart_owner="lyon",
    )


def pair(me: str = "lyon", peer: str = "nevers") -> tuple[InboundSession, OutboundSession, bytes]:
    """A listening session in ``me`` and a dialling one in ``peer``, past the handshake."""
    inbound = InboundSession(KEY, me, frozenset({peer}), NONCE, LIMITS)
    outbound = OutboundSession(KEY, peer, me, SESSION, LIMITS)
    hello = outbound.feed(inbound.challenge())
    assert hello is not None
    return inbound, outbound, hello


def signed(payload: Any, key: bytes = KEY) -> bytes:
    """A correctly authenticated frame around an arbitrary msgpack object."""
    body = msgpack.packb(payload, use_bin_type=True)
    return struct.pack(">I", len(body) + TAG_BYTES) + body + _tag(key, body)


def test_a_cycle_round_trips_in_any_chunking() -> None:
    inbound, outbound, hello = pair()
    state = State(7, (1.5, -2.0), Pose2D(1.0, 2.0, 0.5), Pose2D(2.0, 0.0, math.pi), 3)
    stream = (
        hello + outbound.seal(compress_map(grid())) + outbound.seal(merge()) + outbound.seal(state)
    )
    envs = [env for i in range(0, len(stream), 5) for env in inbound.feed(stream[i : i + 5])]
    assert [e.type for e in envs] == [
        MsgType.HELLO,
        MsgType.MAP,
        MsgType.MERGE,
        MsgType.STATE,
    ]
    assert inbound.peer == "nevers"
    assert inbound.session == SESSION
    got = envs[1].body
    assert isinstance(got, OccupancyGrid)
    assert got.data.dtype == np.int8
    np.testing.assert_array_equal(got.data, grid().data)
    assert (got.version, got.resolution, got.origin) == (3, 0.05, grid().origin)
    assert envs[2].body == merge()
    st_ = envs[3].body
    assert isinstance(st_, State)
    assert st_.seq == 7
    assert st_.center == (1.5, -2.0)
    assert st_.map_version == 3
    assert st_.pose == Pose2D(1.0, 2.0, 0.5)
    assert st_.depart is not None
    assert st_.depart.is_close(Pose2D(2.0, 0.0, -math.pi))


def test_oversize_length_prefix_is_refused_before_the_body() -> None:
    decoder = FrameDecoder(LIMITS)
    with pytest.raises(FrameTooLarge):
        decoder.feed(struct.pack(">I", LIMITS.max_frame_bytes + 1))
    with pytest.raises(ProtocolError):  # the stream stays rejected
        decoder.feed(b"\x00")


def test_frame_without_room_for_a_tag_is_malformed() -> None:
    with pytest.raises(MalformedFrame):
        FrameDecoder(LIMITS).feed(struct.pack(">I", TAG_BYTES) + bytes(TAG_BYTES))


def test_truncated_frame_is_held_not_decoded() -> None:
    inbound, outbound, hello = pair()
    frame = hello + outbound.seal(State(1, None, None, None, None))
    assert len(inbound.feed(frame[:-1])) == 1  # the hello; the state waits for its last byte
    assert inbound.decoder.partial > 0
    assert len(inbound.feed(frame[-1:])) == 1


def test_wrong_key_is_bad_mac() -> None:
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, LIMITS)
    outbound = OutboundSession(
        b"another fleet key, 32 bytes long", "nevers", "lyon", SESSION, LIMITS
    )
    with pytest.raises(BadMac):
        outbound.feed(inbound.challenge())
    forged = signed([1, 1, "nevers", "lyon", 0, [SESSION, NONCE]], key=b"x" * 32)
    with pytest.raises(BadMac):
        inbound.feed(forged)


def test_flipped_bit_is_bad_mac() -> None:
    inbound, _, hello = pair()
    bad = bytearray(hello)
    bad[10] ^= 0x01
    with pytest.raises(BadMac):
        inbound.feed(bytes(bad))


def test_replayed_frame_on_the_same_connection() -> None:
    inbound, outbound, hello = pair()
    frame = outbound.seal(State(1, None, None, None, None))
    inbound.feed(hello + frame)
    with pytest.raises(ReplayError):
        inbound.feed(frame)


def test_recorded_connection_replayed_on_a_new_one() -> None:
    _, outbound, hello = pair()
    recording = hello + outbound.seal(State(1, None, None, None, None))
    fresh = InboundSession(KEY, "lyon", frozenset({"nevers"}), bytes(16), LIMITS)
    with pytest.raises(ReplayError):
        fresh.feed(recording)


def test_frame_for_another_robot_is_refused() -> None:
    """A frame nevers sealed for auckland, replayed to lyon (or reflected to nevers)."""
    _, to_auckland, _ = pair(me="auckland")
    frame = to_auckland.seal(State(1, None, None, None, None))
    inbound, _, hello = pair()
    inbound.feed(hello)
    with pytest.raises(ProtocolError):
        inbound.feed(frame)


def test_unknown_sender_and_missing_hello() -> None:
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, LIMITS)
    stranger = OutboundSession(KEY, "mallory", "lyon", SESSION, LIMITS)
    hello = stranger.feed(inbound.challenge())
    assert hello is not None
    with pytest.raises(ProtocolError):
        inbound.feed(hello)
    inbound2, outbound, _ = pair()
    with pytest.raises(ProtocolError):  # data before the hello
        inbound2.feed(outbound.seal(State(1, None, None, None, None)))


def test_second_hello_is_a_protocol_error() -> None:
    inbound, _, hello = pair()
    inbound.feed(hello)
    again = signed([1, 1, "nevers", "lyon", 5, [SESSION, NONCE]])
    with pytest.raises(ProtocolError):
        inbound.feed(again)


def test_other_protocol_version() -> None:
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, LIMITS)
    with pytest.raises(UnsupportedVersion):
        inbound.feed(signed([2, 1, "nevers", "lyon", 0, [SESSION, NONCE]]))


@pytest.mark.parametrize(
    "body",
    [
        [1, [1.0], None, None, None],  # centre of one coordinate
        [1, None, [0.0, float("nan"), 0.0], None, None],
        [1, None, None, [float("inf"), 0.0, 0.0], None],
        [1, None, None, None, -4],
        [True, None, None, None, None],  # a bool is not a sequence number
        [1, None, None, None],
        {"seq": 1},
        [1, None, [1e9, 0.0, 0.0], None, None],
        [1, [9999.0, 0.0], None, None, None],  # a centre 10 km away: not physically possible
        [1, None, None, [0.0, -101.0, 0.0], None],
    ],
)
def test_state_of_the_wrong_shape(body: Any) -> None:
    inbound, _, hello = pair()
    inbound.feed(hello)
    with pytest.raises(InvalidMessage):
        inbound.feed(signed([1, int(MsgType.STATE), "nevers", "lyon", 1, body]))


def _map_body(**over: Any) -> list[Any]:
    g = grid()
    fields: dict[str, Any] = {
        "version": 1,
        "resolution": 0.05,
        "origin": [0.0, 0.0, 0.0],
        "width": g.width,
        "height": g.height,
        "codec": "zlib",
        "zdata": zlib.compress(g.data.tobytes()),
    }
    fields.update(over)
    return list(fields.values())


@pytest.mark.parametrize(
    "over",
    [
        {"zdata": zlib.compress(bytes(60 * 80 + 1))},  # inflates to more cells than declared
        {"zdata": zlib.compress(bytes(60 * 80 - 1))},
        {"zdata": zlib.compress(bytes(10 * 1024 * 1024))},  # a bomb, stopped at 4800 bytes
        {"zdata": b"not zlib"},
        {"zdata": zlib.compress(np.full(60 * 80, 101, np.uint8).tobytes())},  # cells > 100
        {"zdata": zlib.compress(np.full(60 * 80, -2, np.int8).tobytes())},
        {"width": 1000, "height": 1000},  # over max_map_cells, refused before inflating
        {"width": 0},
        {"resolution": 0.0},
        {"resolution": float("nan")},
        {"resolution": 0.001},  # finer than limits.min_resolution_m: rasters would explode
        {"resolution": 5.0},  # coarser than limits.max_resolution_m
        {"origin": [99.0, 0.0, 0.0]},  # its far corner beyond limits.max_coord_m
        {"codec": "lz4"},
        {"origin": [0.0, 0.0]},
        {"zdata": "text"},
    ],
)
def test_map_of_the_wrong_shape(over: dict[str, Any]) -> None:
    inbound, _, hello = pair()
    inbound.feed(hello)
    with pytest.raises(InvalidMessage):
        inbound.feed(signed([1, int(MsgType.MAP), "nevers", "lyon", 1, _map_body(**over)]))


def test_merge_of_the_wrong_shape() -> None:
    inbound, _, hello = pair()
    inbound.feed(hello)
    many = {f"r{i}": 0.0 for i in range(LIMITS.max_entries + 1)}
    body = [True, many, {}, "similarity", "a", 1.0, None, None]
    with pytest.raises(MalformedFrame):  # msgpack's own map limit stops it
        inbound.feed(signed([1, int(MsgType.MERGE), "nevers", "lyon", 1, body]))
    inbound, _, hello = pair()
    inbound.feed(hello)
    body = [True, {"bad name!": 0.0}, {}, "similarity", "a", 1.0, None, None]
    with pytest.raises(InvalidMessage):
        inbound.feed(signed([1, int(MsgType.MERGE), "nevers", "lyon", 1, body]))


def test_sender_refuses_what_the_receiver_would() -> None:
    _, outbound, _ = pair()
    with pytest.raises(InvalidMessage):
        outbound.seal(State(1, None, Pose2D(math.nan, 0.0, 0.0), None, None))
    with pytest.raises(InvalidMessage):
        outbound.seal(MergeResult(0.0, True, {"x": math.inf}, {}, "m", "o", 1.0))
    rng = np.random.default_rng(1)
    noisy = OccupancyGrid(0.0, 0.05, Pose2D(), rng.integers(-1, 101, (250, 250), dtype=np.int8))
    small = Limits(max_frame_bytes=16 * 1024, bounds=LIMITS.bounds)
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, small)
    sender = OutboundSession(KEY, "nevers", "lyon", SESSION, small)
    sender.feed(inbound.challenge())
    with pytest.raises(FrameTooLarge):
        sender.seal(compress_map(noisy, 1))


def test_compressed_map_is_small_for_a_map_like_grid() -> None:
    cm: CompressedMap = compress_map(grid(300, 300))
    assert len(cm.zdata) < 300 * 300 // 10


def test_a_map_sent_to_peers_and_stations_is_compressed_once() -> None:
    first, second = grid(300, 300, version=3), grid(300, 300, version=4)
    wire, cpu = compressed(first, 6)
    assert cpu > 0.0
    assert wire.zdata == compress_map(first, 6).zdata
    assert compressed(first, 6) == (wire, 0.0)  # the other sender's call: no work
    again, cpu = compressed(second, 6)  # a new map version
    assert (again.version, cpu > 0.0) == (4, True)
    assert compressed(second, 1)[0].zdata == compress_map(second, 1).zdata


def test_load_key(tmp_path: Path) -> None:
    path = tmp_path / "fleet.key"
    path.write_bytes(b"  " + KEY + b"\n")
    path.chmod(0o600)
    assert load_key(path) == KEY
    path.write_bytes(b"short\n")
    with pytest.raises(KeyFileError):
        load_key(path)
    with pytest.raises(KeyFileError):
        load_key(tmp_path / "missing.key")


# --- properties ------------------------------------------------------------------------------

finite = st.floats(-LIMITS.bounds.max_coord_m, LIMITS.bounds.max_coord_m, allow_nan=False)
poses = st.builds(Pose2D, finite, finite, st.floats(-3.14, 3.14))
states = st.builds(
    State,
    st.integers(0, 2**63),
    st.none() | st.tuples(finite, finite),
    st.none() | poses,
    st.none() | poses,
    st.none() | st.integers(0, 2**40),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    states=st.lists(states, min_size=1, max_size=5),
    cells=st.lists(st.integers(-1, 100), min_size=1, max_size=400),
    cuts=st.lists(st.integers(1, 97), min_size=1, max_size=20),
)
def test_round_trip_property(states: list[State], cells: list[int], cuts: list[int]) -> None:
    inbound, outbound, hello = pair()
    data = np.array(cells, dtype=np.int8).reshape(1, -1)
    g = OccupancyGrid(0.0, 0.1, Pose2D(1.0, 2.0, 0.0), data, 9)
    stream = hello + outbound.seal(compress_map(g)) + b"".join(map(outbound.seal, states))
    envs = []
    pos, i = 0, 0
    while pos < len(stream):
        step = cuts[i % len(cuts)]
        envs += inbound.feed(stream[pos : pos + step])
        pos, i = pos + step, i + 1
    assert [e.counter for e in envs] == list(range(len(states) + 2))
    got = envs[1].body
    assert isinstance(got, OccupancyGrid)
    np.testing.assert_array_equal(got.data, data)
    for sent, env in zip(states, envs[2:], strict=True):
        got_state = env.body
        assert isinstance(got_state, State)
        assert (got_state.seq, got_state.center, got_state.map_version) == (
            sent.seq,
            sent.center,
            sent.map_version,
        )
        for a, b in ((got_state.pose, sent.pose), (got_state.depart, sent.depart)):
            assert (a is None) == (b is None)
            assert a is None or b is None or a.is_close(b)  # θ is wrapped to [-π, π)


@settings(max_examples=300, deadline=None)
@given(chunks=st.lists(st.binary(max_size=64), max_size=8))
def test_arbitrary_bytes_only_raise_wire_errors(chunks: list[bytes]) -> None:
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, LIMITS)
    outbound = OutboundSession(KEY, "nevers", "lyon", SESSION, LIMITS)
    for target in (inbound.feed, outbound.feed):
        try:
            for chunk in chunks:
                target(chunk)
        except WireError:
            pass


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=9) | st.dictionaries(st.text(max_size=4), inner, max_size=9)
    ),
    max_leaves=30,
)


@settings(max_examples=200, deadline=None)
@given(
    mtype=st.integers(0, 5),
    body=msgpack_values,
    counter=st.integers(1, 2**64 - 1) | msgpack_values,
)
def test_signed_garbage_only_raises_wire_errors(mtype: int, body: Any, counter: Any) -> None:
    """Even with the right key (a buggy or hostile fleet member) any body shape is either a
    valid message or a WireError."""
    inbound, _, hello = pair()
    inbound.feed(hello)
    try:
        env = inbound.feed(signed([1, mtype, "nevers", "lyon", counter, body]))
    except WireError:
        return
    assert len(env) == 1
    assert isinstance(env[0].body, State | OccupancyGrid | MergeResult)


def test_before_the_hello_only_small_frames_are_buffered() -> None:
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), NONCE, LIMITS)
    with pytest.raises(FrameTooLarge):
        inbound.feed(struct.pack(">I", HANDSHAKE_FRAME_BYTES + 1))
    # after it, in the very same chunk, a frame of the full size passes
    inbound, outbound, hello = pair()
    rng = np.random.default_rng(0)
    noisy = OccupancyGrid(0.0, 0.05, Pose2D(), rng.integers(-1, 101, (100, 100), dtype=np.int8))
    frame = outbound.seal(compress_map(noisy))
    assert len(frame) > 10 * HANDSHAKE_FRAME_BYTES
    envs = inbound.feed(hello + frame)
    assert [e.type for e in envs] == [MsgType.HELLO, MsgType.MAP]


def test_a_bare_length_prefix_counts_as_a_partial_frame() -> None:
    decoder = FrameDecoder(LIMITS)
    assert decoder.feed(struct.pack(">I", 100)) == []
    assert decoder.partial == 4


def test_values_beyond_the_limits_are_counted_as_such() -> None:
    inbound, _, hello = pair()
    inbound.feed(hello)
    with pytest.raises(BeyondLimits) as info:
        inbound.feed(signed([1, int(MsgType.STATE), "nevers", "lyon", 1,
                             [1, [9999.0, 0.0], None, None, None]]))  # fmt: skip
    assert info.value.reason == "out_of_bounds"
    assert "100 m" in str(info.value)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_a_key_others_may_read_is_refused_naming_its_mode(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "fleet.key"
    path.write_bytes(KEY)
    path.chmod(mode)
    with pytest.raises(KeyFileError, match=f"{path} has mode {mode:04o}"):
        load_key(path)
    assert load_key(path, owner_only=False) == KEY


def test_a_systemd_credential_replaces_the_key_file(tmp_path: Path) -> None:
    robot = parse_config(
        {"name": "lyon", "state_dir": str(tmp_path), "net": {"key_file": "fleet.key"}},
        environ={},
    )
    assert fleet_key_path(robot, {}) == (tmp_path / "fleet.key", True)
    creds = tmp_path / "credentials"
    creds.mkdir()
    env = {"CREDENTIALS_DIRECTORY": str(creds)}
    assert fleet_key_path(robot, env) == (tmp_path / "fleet.key", True), "not handed over"
    (creds / "fleet.key").write_bytes(KEY)
    (creds / "fleet.key").chmod(0o440)  # what an ACL's mask looks like
    path, owner_only = fleet_key_path(robot, env)
    assert (path, owner_only) == (creds / "fleet.key", False)
    assert load_key(path, owner_only=owner_only) == KEY
