"""The peers plugin on loopback: three robots exchange state; restarts; hostile clients."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.bus import Bus
from robotd.config import ConfigError, RobotConfig
from robotd.frames import FrameTree, Pose2D
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    Frames,
    OccupancyGrid,
    PeerState,
    SceneCenter,
)
from robotd.net import peers_plugin as peers_module
from robotd.net.peers import OFFLOAD_BYTES, backoff_delay, local_state
from robotd.net.peers_plugin import PeersPlugin
from robotd.net.wire.base import Limits, MsgType
from robotd.net.wire.framing import FrameDecoder, _body_wire, _tag, encode_frame, open_frame
from robotd.net.wire.peer_bodies import Challenge, Hello, compress_map
from robotd.net.wire.sessions import InboundSession
from robotd.plugins import PluginContext
from tests.net.support import (
    GHOST,
    KEY,
    NAMES,
    Fleet,
    expected,
    free_port,
    until,
    world,
    zenoh_endpoints,
)
from tests.support import ROOT


def test_backoff_grows_jittered_and_capped() -> None:
    assert backoff_delay(0, 0.5, 10.0, 0.0) == 0.25
    assert backoff_delay(0, 0.5, 10.0, 0.999) < 0.5
    assert backoff_delay(3, 0.5, 10.0, 0.0) == 2.0
    assert backoff_delay(50, 0.5, 10.0, 0.999) < 10.0
    assert backoff_delay(10_000, 0.5, 10.0, 0.0) == 5.0


def test_local_state_reads_the_frame_tree() -> None:
    _, center, frames, _ = world(2)
    state = local_state(4, center, frames, 7)
    c, pose, depart = expected(2)
    assert state.center == c
    assert state.pose is not None
    assert state.pose.is_close(pose)
    assert state.depart is not None
    assert state.depart.is_close(depart)
    assert state.map_version == 7
    bare = local_state(1, None, Frames(0.0, FrameTree()), None)
    assert (bare.center, bare.pose, bare.depart) == (None, None, None)
    no_depart = Frames(0.0, FrameTree().with_edge("map", "center", Pose2D(1.0, 0.0, 0.0)))
    assert local_state(1, None, no_depart, None).depart is None


def test_peers_without_a_key_is_a_config_error(
    robot_config: Callable[..., RobotConfig], tmp_path: Path
) -> None:
    peers = [{"name": "nevers", "host": "127.0.0.1", "port": 1}]
    with pytest.raises(ConfigError, match="key_file"):
        PeersPlugin(robot_config(net={"peers": peers}))
    short = tmp_path / "short.key"
    short.write_bytes(b"tiny")
    short.chmod(0o600)
    with pytest.raises(ConfigError, match="key_file"):
        PeersPlugin(robot_config(net={"peers": peers, "key_file": str(short)}))


async def test_a_key_not_provisioned_yet_is_waited_for(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    transport: str,
) -> None:
    monkeypatch.setattr(peers_module, "KEY_RETRY_S", 0.01)
    key = tmp_path / "later.key"
    peers = [{"name": "nevers", "host": "127.0.0.1", "port": 1}]
    net: dict[str, Any] = {"peers": peers, "listen_port": free_port()}
    if transport == "zenoh":
        ports = {"lyon": free_port(), "nevers": free_port()}
        net = {"transport": "zenoh", "zenoh": zenoh_endpoints("lyon", ports)}
    robot = robot_config(name="lyon", net={**net, "key_file": str(key)})
    plugin = PeersPlugin(robot)
    assert plugin.key is None
    task = asyncio.create_task(plugin.run(make_ctx(robot, "peers")))
    try:
        await asyncio.sleep(0.05)
        assert not plugin.listening.is_set()
        await asyncio.to_thread(key.write_text, "k" * 32)
        await asyncio.sleep(0.05)
        assert not plugin.listening.is_set(), "readable by others: not used"
        await asyncio.to_thread(key.chmod, 0o600)
        async with asyncio.timeout(5):
            await plugin.listening.wait()
        assert plugin.key == b"k" * 32
    finally:
        await cancel_and_wait(task)


# --- three robots on loopback --------------------------------------------------------------------


async def test_states_flow_between_three_robots(fleet: Fleet) -> None:
    for me in NAMES:
        robot = fleet.robots[me]
        for i, peer in enumerate(NAMES):
            if peer == me:
                continue
            # Our own link to the peer may not have written yet when its first state comes.
            state = await robot.state_of(
                peer, lambda s: s.map is not None and s.merge is not None and s.bytes_out > 0
            )
            c, pose, depart = expected(i)
            grid, _, _, merge = world(i)
            assert state.connected
            assert state.center == c
            assert state.pose is not None
            assert state.pose.is_close(pose)
            assert state.depart is not None
            assert state.depart.is_close(depart)
            assert state.map is not None
            np.testing.assert_array_equal(state.map.data, grid.data)
            assert state.map.origin.is_close(grid.origin)
            assert state.map.version == 1
            assert state.merge is not None
            assert state.merge.rotations == merge.rotations
            assert state.merge.accepted == merge.accepted
            assert state.bytes_in > grid.width  # the map came in, compressed
            assert state.bytes_out > 0

    # The map is sent once per version: later cycles carry only the small state.
    nevers = fleet.robots["nevers"]
    first = await nevers.state_of("lyon")
    later = [await nevers.state_of("lyon") for _ in range(4)]
    steps = np.diff([first.bytes_in, *(s.bytes_in for s in later)])
    compressed = len(compress_map(world(0)[0]).zdata)
    assert steps.max() < compressed, (steps, compressed)

    # A new version goes out at the next cycle.
    fleet.robots["lyon"].publish(0, version=2)
    updated = await nevers.state_of("lyon", lambda s: s.map is not None and s.map.version == 2)
    assert updated.map is not None
    assert fleet.robots["lyon"].plugin.links["nevers"].connects_out == 1


async def test_poses_go_at_the_controllers_pace_and_maps_only_when_changed(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
    transport: str,
) -> None:
    """A map that changes at every state goes out once per ``period_s``; the pose at every
    ``pose_period_s`` (issue 18: peers' positions in the common frame are current)."""
    f = Fleet(robot_config, make_ctx, ports, key_file, transport, period_s=1.0, pose_period_s=0.05)
    lyon, nevers = f.start("lyon", 0), f.start("nevers", 1)
    try:
        await nevers.state_of("lyon", lambda s: s.map is not None)
        heard: list[PeerState] = []
        for k in range(2, 42):  # lyon moves and its map changes before every state heard
            lyon.publish(0, version=k)
            pose = Pose2D(1.0 + 0.01 * k, 1.0, 0.0)
            tree = lyon.bus.latest(FRAMES).tree.with_edge("map", "base_link", pose)  # type: ignore[union-attr]
            lyon.bus.publish(FRAMES, Frames(time.monotonic(), tree))
            heard.append(await nevers.state_of("lyon"))
        versions = [s.map.version for s in heard if s.map is not None]
        poses = [s.pose for s in heard]
        assert len(set(versions)) <= len(heard) // 4, versions  # maps: at most every period_s
        assert len({(p.x, p.y) for p in poses if p is not None}) >= len(heard) // 2  # fresh poses
        runs = [len(list(g)) for _, g in itertools.groupby(versions)]
        assert max(runs) >= 4, runs  # several fresh poses within one map's period
    finally:
        await f.stop()


async def test_killed_peer_is_kept_then_reconnected(fleet: Fleet) -> None:
    lyon = fleet.robots["lyon"]
    before = await lyon.state_of("nevers", lambda s: s.map is not None)
    await fleet.robots["nevers"].stop()
    gone = await lyon.state_of("nevers", lambda s: not s.connected)
    assert gone.center == before.center  # the last known state stays, with its age
    assert gone.map is not None
    assert gone.age(time.monotonic()) >= 0.0
    # auckland keeps flowing while nevers is down.
    await lyon.state_of("auckland", lambda s: s.connected)

    # nevers comes back on the same port, with a new session.
    nevers = fleet.start("nevers", 5)
    back = await lyon.state_of("nevers", lambda s: s.connected)
    assert back.center == expected(5)[0]
    assert nevers.plugin.session != fleet.robots["lyon"].plugin.session
    # and lyon's outbound link to nevers was redialled (its backoff may still be running
    # when nevers has heard from lyon already):
    from_lyon = await nevers.state_of("lyon")
    assert from_lyon.center == expected(0)[0]
    await until(lambda: lyon.plugin.links["nevers"].connects_out >= 2, "lyon redialled nevers")
    assert lyon.plugin.links["nevers"].accepts_in >= 2


async def test_restarted_peer_old_map_is_forgotten(fleet: Fleet) -> None:
    lyon = fleet.robots["lyon"]
    await lyon.state_of("nevers", lambda s: s.map is not None)
    await fleet.robots["nevers"].stop()
    await lyon.state_of("nevers", lambda s: not s.connected)
    bus = Bus()
    plugin = PeersPlugin(fleet.config("nevers"))
    task = asyncio.create_task(plugin.run(fleet.make_ctx(plugin.robot, "peers", shared_bus=bus)))
    try:
        bus.publish(CENTER, SceneCenter(0.0, 9.0, 9.0))  # no map yet after the restart
        back = await lyon.state_of("nevers", lambda s: s.connected)
        assert back.center == (9.0, 9.0)
        assert back.map is None
        assert back.merge is None
    finally:
        await cancel_and_wait(task)


# --- hostile clients ---------------------------------------------------------------------------


class Client:
    """A raw TCP client of lyon's listening port, for hostile input."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.nonce = b""

    @classmethod
    async def connect(cls, port: int) -> Client:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        client = cls(reader, writer)
        decoder = FrameDecoder(Limits())
        frames: list[bytes] = []
        while not frames:
            chunk = await reader.read(4096)
            assert chunk, "closed before the challenge"
            frames = decoder.feed(chunk)
        env = open_frame(KEY, frames[0], Limits())
        assert isinstance(env.body, Challenge)
        client.nonce = env.body.nonce
        return client

    def hello(self, key: bytes = KEY, name: str = GHOST) -> bytes:
        body = Hello(os.urandom(16), self.nonce)
        return encode_frame(key, name, "lyon", 0, body, Limits())

    def frame(self, counter: int, body: Any, mtype: MsgType = MsgType.STATE) -> bytes:
        """A frame with a valid tag around any body (what a buggy fleet member could send)."""
        return self.signed(msgpack.packb([1, int(mtype), GHOST, "lyon", counter, body]))

    @staticmethod
    def signed(payload: bytes) -> bytes:
        return struct.pack(">I", len(payload) + 32) + payload + _tag(KEY, payload)

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        with contextlib.suppress(ConnectionError):
            await self.writer.drain()

    async def closed_by_server(self) -> None:
        """Wait until lyon closes the connection (it reads EOF or a reset)."""
        async with asyncio.timeout(30):
            with contextlib.suppress(ConnectionError):
                while await self.reader.read(4096):
                    pass
        self.writer.close()
        with contextlib.suppress(ConnectionError):
            await self.writer.wait_closed()


def state_frame(client: Client, counter: int) -> bytes:
    return client.frame(counter, [counter, [0.0, 0.0], None, None, None])


async def trickle(client: Client, data: bytes) -> None:
    """A slow-loris sender: one byte at a time, forever slower than the frame timeout."""
    with contextlib.suppress(ConnectionError):
        for byte in data:
            client.writer.write(bytes([byte]))
            await client.writer.drain()
            await asyncio.sleep(0.05)
            if client.reader.at_eof():
                return


ATTACKS: dict[str, tuple[str, Callable[[Client], bytes]]] = {
    "random_bytes": ("", lambda c: np.random.default_rng(7).bytes(5000)),
    "oversize_prefix": ("too_large", lambda c: struct.pack(">I", 2**31) + b"\x00" * 16),
    "truncated": ("truncated", lambda c: c.hello()[:-5]),
    "wrong_key": ("bad_mac", lambda c: c.hello(key=b"k" * 32)),
    "not_msgpack": ("malformed", lambda c: c.hello() + c.signed(b"\xc1\xc1\xc1")),
    "wrong_shape": ("invalid", lambda c: c.hello() + c.frame(1, {"pose": "here"})),
    "nan_pose": ("invalid", lambda c: c.hello() + c.frame(1, [1, None, [math.nan, 0, 0], None,
                                                               None])),
    "replayed_frame": ("replay", lambda c: c.hello() + state_frame(c, 1) + state_frame(c, 1)),
    "stranger": ("protocol", lambda c: c.hello(name="mallory")),
    "no_hello": ("protocol", lambda c: state_frame(c, 1)),
}  # fmt: skip


async def test_hostile_input_is_rejected_counted_and_harmless(
    tcp_fleet: Fleet, caplog: pytest.LogCaptureFixture
) -> None:
    fleet = tcp_fleet
    lyon = fleet.robots["lyon"]
    port = fleet.ports["lyon"]
    for peer in ("nevers", "auckland"):
        await lyon.state_of(peer)
    rejected = lyon.plugin.rejected

    def hostile() -> int:
        """Rejections not charged to the real peers."""
        real = sum(lyon.plugin.links[p].rejected.total() for p in ("nevers", "auckland"))
        return rejected.total() - real

    for label, (reason, make) in ATTACKS.items():
        total, count = hostile(), rejected[reason]
        client = await Client.connect(port)
        payload = make(client)
        await client.send(payload)
        if label == "truncated":  # part of a frame, then hang up (half-close: lyon sees EOF)
            client.writer.write_eof()
        await client.closed_by_server()
        assert hostile() == total + 1, label
        if reason:
            assert rejected[reason] == count + 1, (label, dict(rejected))

    # A recorded hello replayed on a new connection does not answer its challenge.
    old = await Client.connect(port)
    recorded = old.hello()
    old.writer.close()
    replayer = await Client.connect(port)
    count = rejected["replay"]
    await replayer.send(recorded)
    await replayer.closed_by_server()
    assert rejected["replay"] == count + 1

    # Slow-loris, before and after the hello, and a silent authenticated link: while they
    # hang on, the real peers' states keep coming, both ways.
    loris = await Client.connect(port)
    slow_hello = asyncio.create_task(trickle(loris, loris.hello()))
    loris2 = await Client.connect(port)
    await loris2.send(loris2.hello())
    slow_frame = asyncio.create_task(trickle(loris2, state_frame(loris2, 1)))
    seqs = [(await lyon.state_of("nevers")).seq for _ in range(3)]
    assert seqs == sorted(seqs)
    await lyon.state_of("auckland")
    await fleet.robots["nevers"].state_of("lyon")
    for client in (loris, loris2):
        await client.closed_by_server()
    await slow_hello
    await slow_frame
    quiet = await Client.connect(port)  # after loris2: a new link as ghost replaces the old
    await quiet.send(quiet.hello())
    await lyon.state_of("nevers")
    await quiet.closed_by_server()
    assert rejected["handshake_timeout"] >= 1
    assert rejected["slow_frame"] >= 1
    assert rejected["silent"] >= 1
    assert lyon.plugin.links[GHOST].rejected["slow_frame"] >= 1

    # Nothing crashed; the fleet still talks.
    assert not lyon.task.done()
    after = await lyon.state_of("nevers")
    assert after.connected
    assert after.seq > seqs[-1] or after.seq < seqs[0]  # later (or a fresh session)
    assert lyon.plugin.links["nevers"].rejected.total() == 0
    assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


async def test_connection_flood_is_capped(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
) -> None:
    f = Fleet(robot_config, make_ctx, ports, key_file, max_pending=3, handshake_timeout_s=5.0)
    lyon = f.start("lyon", 0)
    try:
        async with asyncio.timeout(30):
            await lyon.plugin.listening.wait()
        clients = [await Client.connect(ports["lyon"]) for _ in range(3)]
        reader, writer = await asyncio.open_connection("127.0.0.1", ports["lyon"])
        extra = Client(reader, writer)
        await extra.closed_by_server()
        assert lyon.plugin.rejected["pending_full"] == 1
        for client in clients:
            client.writer.close()
            await client.closed_by_server()
    finally:
        await f.stop()


async def test_connections_arriving_while_it_stops_are_closed_not_leaked(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
) -> None:
    """Clients keep connecting while lyon's plugin stops: every connection it accepted ends
    (EOF or reset) when it stops, none is left open for the garbage collector to find."""
    f = Fleet(robot_config, make_ctx, ports, key_file, handshake_timeout_s=30.0)
    lyon = f.start("lyon", 0)
    writers: list[asyncio.StreamWriter] = []
    ended: list[bool] = []

    async def connect_and_wait_for_the_end() -> None:
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", ports["lyon"])
        except OSError:
            return  # refused: the listening socket was closed first
        writers.append(writer)
        with contextlib.suppress(ConnectionError):
            while await reader.read(4096):
                pass
        ended.append(True)

    try:
        async with asyncio.timeout(30):
            await lyon.plugin.listening.wait()
        clients = []
        for _ in range(40):
            clients.append(asyncio.create_task(connect_and_wait_for_the_end()))
            await asyncio.sleep(0.002)
        stopping = asyncio.create_task(lyon.stop())
        for _ in range(40):  # and more while it stops
            clients.append(asyncio.create_task(connect_and_wait_for_the_end()))
            await asyncio.sleep(0)
        await stopping
        _, pending = await asyncio.wait(clients, timeout=5.0)
        assert not pending, f"{len(pending)} of {len(writers)} accepted connections left open"
        assert len(ended) == len(writers)
    finally:
        for writer in writers:
            writer.close()
        await f.stop()


async def test_big_map_is_decoded_off_the_loop(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
    transport: str,
) -> None:
    """A map whose frame exceeds OFFLOAD_BYTES (noisy, so it compresses badly) is read in
    many chunks and decoded in a worker thread; it arrives intact."""
    f = Fleet(robot_config, make_ctx, ports, key_file, transport)
    lyon, nevers = f.start("lyon", 0), f.start("nevers", 1)
    try:
        rng = np.random.default_rng(3)
        data = rng.integers(-1, 101, (300, 300), dtype=np.int8)
        lyon.bus.publish(MAP, OccupancyGrid(0.0, 0.05, Pose2D(), data, version=9))
        got = await nevers.state_of("lyon", lambda s: s.map is not None and s.map.version == 9)
        assert got.map is not None
        np.testing.assert_array_equal(got.map.data, data)
        assert lyon.plugin.links["nevers"].bytes_out > OFFLOAD_BYTES
    finally:
        await f.stop()


async def test_black_hole_peer_does_not_stall_the_others(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
) -> None:
    """ghost accepts connections and never answers: lyon's link to it times out and redials
    with backoff while nevers and lyon keep exchanging states."""
    accepted: asyncio.Queue[asyncio.StreamWriter] = asyncio.Queue()

    def hold(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        accepted.put_nowait(writer)

    hole = await asyncio.start_server(hold, "127.0.0.1", ports[GHOST])
    f = Fleet(robot_config, make_ctx, ports, key_file)
    lyon, nevers = f.start("lyon", 0), f.start("nevers", 1)
    writers: list[asyncio.StreamWriter] = []
    try:
        async with asyncio.timeout(30):
            while len(writers) < 4:  # two from each robot: the first ones timed out
                writers.append(await accepted.get())
        await nevers.state_of("lyon")
        await lyon.state_of("nevers")
        assert lyon.plugin.links[GHOST].outbound_ends["timeout"] >= 1
        assert lyon.plugin.links[GHOST].connects_out == 0
    finally:
        await f.stop()
        for writer in writers:
            writer.close()
        hole.close()
        await hole.wait_closed()


async def test_without_peers_the_plugin_idles(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    plugin = PeersPlugin(robot_config())
    task = asyncio.create_task(plugin.run(make_ctx(plugin.robot, "peers")))
    await asyncio.sleep(0)
    assert not task.done()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert plugin.port is None


async def test_a_robot_with_another_key_is_refused_both_ways(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
    tmp_path: Path,
) -> None:
    """nevers has a different fleet key: each side's challenge fails the other's check
    (bad_mac on both outbound links), so no hello is ever sent and no state accepted;
    lyon and auckland go on talking."""
    other = tmp_path / "other.key"
    other.write_bytes(b"a different fleet key of enough bytes")
    other.chmod(0o600)
    f = Fleet(robot_config, make_ctx, ports, key_file)
    lyon = f.start("lyon", 0)
    g = Fleet(robot_config, make_ctx, ports, other)
    nevers = g.start("nevers", 1)
    auckland = f.start("auckland", 2)
    try:
        await lyon.state_of("auckland")
        async with asyncio.timeout(30):
            while not (
                lyon.plugin.links["nevers"].outbound_ends["bad_mac"]
                and nevers.plugin.links["lyon"].outbound_ends["bad_mac"]
            ):
                await lyon.state_of("auckland")  # paced by the real traffic, not a sleep
        assert lyon.plugin.links["nevers"].connects_out == 0
        assert lyon.plugin.links["nevers"].accepts_in == 0
        assert auckland.plugin.links["nevers"].connects_out == 0
    finally:
        await g.stop()
        await f.stop()


async def test_a_peer_that_stops_reading_is_dropped_on_write_timeout(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
) -> None:
    """ghost answers the handshake and then never reads: once the socket buffers are full,
    lyon's write times out, the link is dropped and redialled; nevers is not held up."""
    writers: list[asyncio.StreamWriter] = []

    def stall(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = InboundSession(KEY, GHOST, frozenset({"lyon"}), os.urandom(16),
                                      Limits())  # fmt: skip
        writer.write(session.challenge())
        writer.transport.pause_reading()  # and never read again
        writers.append(writer)

    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # small, so it fills fast
    sock.bind(("127.0.0.1", ports[GHOST]))
    hole = await asyncio.start_server(stall, sock=sock)
    f = Fleet(robot_config, make_ctx, ports, key_file, write_timeout_s=0.3, period_s=0.05)
    lyon, nevers = f.start("lyon", 0), f.start("nevers", 1)
    rng = np.random.default_rng(5)
    try:
        for version in range(2, 400):
            if lyon.plugin.links[GHOST].outbound_ends["timeout"]:
                break
            data = rng.integers(-1, 101, (450, 450), dtype=np.int8)  # ~170 kB compressed
            lyon.bus.publish(MAP, OccupancyGrid(0.0, 0.05, Pose2D(), data, version))
            await nevers.state_of("lyon", lambda s, v=version: s.map is not None
                                  and s.map.version == v)  # fmt: skip
        assert lyon.plugin.links[GHOST].outbound_ends["timeout"] >= 1
        assert lyon.plugin.links[GHOST].connects_out >= 1
    finally:
        await f.stop()
        for writer in writers:
            writer.close()
        hole.close()
        await hole.wait_closed()


# --- pending slots under a flood -------------------------------------------------------------


class LogLines:
    """A plugin logger that keeps what it was asked to write (level, event, fields)."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str, dict[str, Any]]] = []

    def bind(self, **_: Any) -> LogLines:
        return self

    def _at(self, level: str) -> Callable[..., None]:
        def log(event: str, **fields: Any) -> None:
            self.lines.append((level, event, fields))

        return log

    def __getattr__(self, level: str) -> Callable[..., None]:
        if level not in ("debug", "info", "warning", "error", "exception"):
            raise AttributeError(level)
        return self._at(level)

    def count(self, *levels: str) -> int:
        return sum(1 for level, _, _ in self.lines if level in levels)


@pytest.mark.parametrize(
    ("sources", "first"),
    [(1, 2), (100, 2), (1, 1)],
    ids=["one_address", "an_address_each", "the_peers_own_address"],
)
async def test_a_peer_reconnects_while_100_hostile_clients_hammer_its_port(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    ports: dict[str, int],
    key_file: Path,
    sources: int,
    first: int,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Issue 14: 24 clients reconnecting at once held all 16 inbound slots and a real peer
    could not get back in for 28 s, while every refusal wrote a warning. Now strangers
    have bounded pending slots per address, enough that a flood of 100 on the peer's own
    address (loopback here) leaves it room, and the peers' addresses are spared. The flood
    runs in a process of its own (tests/net/support_flood.py), as it would on another machine."""
    f = Fleet(robot_config, make_ctx, ports, key_file)
    log = LogLines()
    lyon = f.start("lyon", 0, log)
    refusals = lyon.bus.subscribe(peers_module.PEERS_REJECTED, "latest", name="test")
    flood: asyncio.subprocess.Process | None = None
    try:
        async with asyncio.timeout(30):
            await lyon.plugin.listening.wait()
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.net.support_flood", str(ports["lyon"]), "--clients", "100",
            "--sources", str(sources), "--first", str(first), cwd=ROOT,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        async with asyncio.timeout(120):  # the flood is on: slots taken, connections refused
            async for counts in refusals:
                if sum(counts.counts.get("unauthenticated", {}).values()) >= 100:
                    break
        start = time.monotonic()
        f.start("nevers", 1)
        back = await lyon.state_of("nevers", lambda s: s.connected, wait_s=120)
        took = time.monotonic() - start
        refused = sum(lyon.plugin.unauthenticated.values())
        print(f"\nnevers reconnected to lyon in {took:.3f} s (asyncio debug mode) under a flood "
              f"from {sources} address(es) from 127.0.0.{first}: "
              f"{dict(lyon.plugin.unauthenticated)}")  # fmt: skip
        assert back.connected
        assert lyon.plugin.links["nevers"].accepts_in >= 1
        assert len(lyon.plugin.transport.pending) <= lyon.plugin.net.max_pending
        # Hundreds of refusals, a handful of lines: one per reason and address at most.
        warnings = [fields for level, _, fields in log.lines if level == "warning"]
        keys = {(w.get("reason"), w.get("origin")) for w in warnings}
        assert refused >= 100
        assert len(warnings) == len(keys) <= 2 * min(sources, 64) + 2
        assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    finally:
        if flood is not None:
            assert flood.stdin is not None
            flood.stdin.close()
            await flood.wait()
        refusals.close()
        await f.stop()


async def test_a_state_off_the_peers_own_map_is_dropped_and_counted(tcp_fleet: Fleet) -> None:
    """A centre or pose far from the map its robot sent is not physically possible: that
    state is dropped (the link stays), counted for that peer and published for ctl status."""
    fleet = tcp_fleet
    lyon = fleet.robots["lyon"]
    port = fleet.ports["lyon"]
    await lyon.state_of("nevers")
    rejected = lyon.bus.subscribe(peers_module.PEERS_REJECTED, "latest", name="test")
    grid = OccupancyGrid(0.0, 0.05, Pose2D(-2.0, -2.0, 0.0), np.zeros((80, 80), np.int8), 1)
    client = await Client.connect(port)
    try:
        map_body = _body_wire(compress_map(grid))
        off_map = [2, [1.0, 1.0], [40.0, 0.0, 0.0], None, 1]  # 39 m beyond a 4 m map
        on_map = [3, [1.0, 1.0], [0.5, 0.0, 0.0], None, 1]
        await client.send(client.hello() + client.frame(1, map_body, MsgType.MAP)
                          + client.frame(2, off_map) + client.frame(3, on_map))  # fmt: skip
        state = await lyon.state_of(GHOST)
        assert state.seq == 3, "the state off the map never came out"
        assert lyon.plugin.links[GHOST].rejected == {"pose_outside_map": 1}
        async with asyncio.timeout(30):
            async for counts in rejected:
                if GHOST in counts.counts:
                    break
        assert counts.counts[GHOST] == {"pose_outside_map": 1}
    finally:
        client.writer.close()
        rejected.close()
