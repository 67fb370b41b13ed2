"""The Zenoh transport's own defences on loopback: forgery, a replayed old session, oversize
samples and challenges, strangers. A tap (a Zenoh session of the test's, dialled into the
robots' endpoints: no multicast) records and injects samples as an attacker on the LAN
would; the robots are real PeersPlugins (the shared peer tests are in test_peers.py)."""

from __future__ import annotations

import asyncio
import json
import os
import re
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from robotd.config import ConfigError, RobotConfig
from robotd.net.wire.base import LEN_BYTES, SESSION_BYTES, Limits
from robotd.net.wire.framing import encode_frame
from robotd.net.wire.peer_bodies import Challenge, State
from robotd.net.zenoh import ZenohTransport, session_key
from robotd.plugins import PluginContext
from tests.net.support import GHOST, KEY, NAMES, Fleet, Robot, expected, free_port, until


class Tap:
    """An attacker's Zenoh session on the robots' network: it hears every sample and may
    publish and query anything, but has no fleet key unless the test hands one over."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.heard: dict[str, list[bytes]] = {}
        self._subs: list[Any] = []

    @classmethod
    async def open(cls, ports: dict[str, int]) -> Tap:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        endpoints = [f"tcp/127.0.0.1:{p}" for name, p in ports.items() if name != GHOST]
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return cls(await asyncio.to_thread(zenoh.open, conf))

    def record(self, name: str) -> list[bytes]:
        samples = self.heard.setdefault(name, [])
        self._subs.append(
            self.session.declare_subscriber(
                f"robotd/peers/{name}", lambda s: samples.append(s.payload.to_bytes())
            )
        )
        return samples

    def put(self, name: str, data: bytes) -> None:
        self.session.put(f"robotd/peers/{name}", data)

    async def ask(self, name: str, payload: bytes) -> list[bytes]:
        def get() -> list[bytes]:
            replies = self.session.get(f"robotd/challenge/{name}", payload=payload, timeout=1.0)
            return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

        return await asyncio.to_thread(get)

    async def close(self) -> None:
        await asyncio.to_thread(self.session.close)


def transport_of(robot: Robot) -> ZenohTransport:
    assert isinstance(robot.plugin.transport, ZenohTransport)
    return robot.plugin.transport


@pytest.fixture
async def pair(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    key_file: Path,
) -> AsyncIterator[tuple[Fleet, Tap]]:
    """lyon and nevers on Zenoh, hearing each other, and a tap on their endpoints."""
    ports = {name: free_port() for name in (*NAMES, GHOST)}
    fleet = Fleet(robot_config, make_ctx, ports, key_file, "zenoh")
    lyon = fleet.start("lyon", 0)
    fleet.start("nevers", 1)
    tap = await Tap.open({n: ports[n] for n in ("lyon", "nevers")})
    try:
        await lyon.state_of("nevers")
        yield fleet, tap
    finally:
        await tap.close()
        await fleet.stop()


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.key"
    path.write_bytes(KEY + b"\n")
    path.chmod(0o600)
    return path


def forged_state(key: bytes, session: bytes, counter: int) -> bytes:
    body = State(counter, (0.0, 0.0), None, None, None)
    return (
        session
        + encode_frame(session_key(key, session), "nevers", "", counter, body, Limits())[LEN_BYTES:]
    )


async def test_forged_strange_and_oversize_samples_are_refused_and_counted(
    pair: tuple[Fleet, Tap],
) -> None:
    fleet, tap = pair
    lyon, nevers = fleet.robots["lyon"], fleet.robots["nevers"]
    plugin = lyon.plugin
    genuine = tap.record("nevers")
    await until(lambda: len(genuine) >= 3, "the tap hears nevers")

    # Another key, under any session id: the tag fails.
    tap.put("nevers", forged_state(b"not the fleet key, 32 bytes long", os.urandom(16), 10**6))
    await until(lambda: plugin.unauthenticated["bad_mac"] >= 1, "a forged frame refused")
    # nevers' own frame under another session id: its tag binds it to its own session.
    tap.put("nevers", os.urandom(SESSION_BYTES) + genuine[-1][SESSION_BYTES:])
    await until(lambda: plugin.unauthenticated["bad_mac"] >= 2, "a re-labelled frame refused")
    # A name the fleet does not allow: refused before its tag is even computed.
    tap.put("mallory", genuine[-1])
    await until(lambda: plugin.unauthenticated["protocol"] >= 1, "a stranger refused")
    # A sample over max_frame_bytes: refused on its length.
    limit = plugin.net.max_frame_bytes
    tap.put("nevers", b"\x00" * (SESSION_BYTES + limit + 1))
    await until(lambda: plugin.unauthenticated["too_large"] >= 1, "an oversize sample refused")
    # Far beyond: Zenoh itself drops it (transport/link/rx/max_message_size) and the link stays.
    tap.put("nevers", b"\x00" * (4 * limit))
    # A challenge too large, and one sealed with another key: no answer.
    assert await tap.ask("lyon", b"\x00" * 1024) == []
    await until(lambda: plugin.unauthenticated["too_large"] >= 2, "an oversize challenge")
    wrong = encode_frame(
        b"not the fleet key, 32 bytes long", "nevers", "lyon", 0, Challenge(os.urandom(16)),
        Limits(),
    )[LEN_BYTES:]  # fmt: skip
    assert await tap.ask("lyon", wrong) == []
    await until(lambda: plugin.unauthenticated["bad_mac"] >= 3, "a forged challenge refused")

    # None of it was charged to nevers, whose states keep flowing.
    assert plugin.links["nevers"].rejected.total() == 0
    state = await lyon.state_of("nevers", lambda s: s.connected)
    assert state.center == expected(1)[0]
    assert nevers.plugin.links["lyon"].rejected.total() == 0  # (it refused mallory too)


async def test_a_replayed_session_is_refused_whether_its_robot_is_down_or_back(
    pair: tuple[Fleet, Tap],
) -> None:
    """A recording of nevers' first boot: replayed within that session its counters are
    old; replayed while nevers is down nobody answers the challenge; replayed once nevers is
    back, nevers answers with its new session. Never is a recorded state delivered again."""
    fleet, tap = pair
    lyon = fleet.robots["lyon"]
    plugin, transport = lyon.plugin, transport_of(lyon)
    recording = tap.record("nevers")
    await until(lambda: len(recording) >= 10, "a recording of nevers")
    old = list(recording)
    old_session = old[0][:SESSION_BYTES]

    # Within the session: the counters are behind.
    for sample in old:
        tap.put("nevers", sample)
    await until(lambda: plugin.links["nevers"].rejected["replay"] >= 1, "in-session replay")

    # nevers down: the recording's session is not believed again, nobody answers for it.
    await fleet.robots["nevers"].stop()
    await lyon.state_of("nevers", lambda s: not s.connected)
    assert plugin.rejected["silent"] >= 1

    def replay() -> None:
        for sample in old[-3:]:
            tap.put("nevers", sample)

    await until(
        lambda: plugin.unauthenticated["unverified"] >= 1, "an unanswered challenge", replay
    )
    assert transport.senders["nevers"].session is None
    assert plugin.snapshot()["transport"]["unverified"] > 0  # the recording, never delivered

    # nevers back with a new session: it answers for that one, the recording is a replay.
    nevers = fleet.start("nevers", 5)
    back = await lyon.state_of("nevers", lambda s: s.connected)
    assert back.center == expected(5)[0]
    assert transport.senders["nevers"].session == nevers.plugin.session != old_session
    before = plugin.links["nevers"].rejected["replay"]
    await until(
        lambda: plugin.links["nevers"].rejected["replay"] > before, "old session refused", replay
    )
    after = await lyon.state_of("nevers")
    assert after.center == expected(5)[0]


async def test_a_robot_with_another_key_is_refused_both_ways(
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    key_file: Path,
    tmp_path: Path,
) -> None:
    """nevers has another fleet key: its samples and its challenges fail lyon's tags, and
    lyon's fail nevers'; lyon and auckland go on talking."""
    other = tmp_path / "other.key"
    other.write_bytes(b"a different fleet key of enough bytes")
    other.chmod(0o600)
    ports = {name: free_port() for name in (*NAMES, GHOST)}
    f = Fleet(robot_config, make_ctx, ports, key_file, "zenoh")
    g = Fleet(robot_config, make_ctx, ports, other, "zenoh")
    lyon, nevers, auckland = f.start("lyon", 0), g.start("nevers", 1), f.start("auckland", 2)
    try:
        await lyon.state_of("auckland")
        await auckland.state_of("lyon")
        await until(
            lambda: (
                lyon.plugin.unauthenticated["bad_mac"] >= 1
                and nevers.plugin.unauthenticated["bad_mac"] >= 1
            ),
            "both sides refuse the other's frames",
        )
        for robot in (lyon, auckland):
            assert robot.plugin.links.get("nevers") is None or (
                robot.plugin.links["nevers"].accepts_in == 0
            )
        assert lyon.plugin.links["auckland"].rejected.total() == 0
    finally:
        await g.stop()
        await f.stop()


def test_client_mode_needs_a_router(robot_config: Callable[..., RobotConfig]) -> None:
    with pytest.raises(Exception, match="router"):
        robot_config(net={"transport": "zenoh", "zenoh": {"mode": "client", "allow": ["*"]}})


def test_the_names_allowed_are_patterns_and_never_ourselves(
    robot_config: Callable[..., RobotConfig], key_file: Path
) -> None:
    from robotd.net.peers_plugin import PeersPlugin

    net = {"transport": "zenoh", "key_file": str(key_file), "zenoh": {"allow": ["tb-*", "base"]}}
    plugin = PeersPlugin(robot_config(name="tb-01", net=net))
    transport = ZenohTransport(plugin, KEY)
    assert transport.allowed("tb-02")
    assert transport.allowed("base")
    assert not transport.allowed("tb-01")  # our own name
    assert not transport.allowed("lyon")
    assert not transport.allowed("tb-x/../y")  # not a robot name, whatever the pattern


def test_a_session_key_is_bound_to_its_session() -> None:
    a, b = os.urandom(SESSION_BYTES), os.urandom(SESSION_BYTES)
    assert session_key(KEY, a) != session_key(KEY, b)
    assert session_key(KEY, a) != session_key(b"another fleet key, 32 bytes long", a)
    assert session_key(KEY, a) == session_key(KEY, a)


@pytest.mark.parametrize(
    ("field", "endpoint"),
    [
        ("connect", "garbage"),
        ("connect", "tcp/10.0.0.1"),  # no port
        ("connect", "tcp/10.0.0.1:99999"),
        ("connect", "carrier-pigeon/10.0.0.1:7447"),
        ("listen", "tcp/:7447"),
        ("listen", "tcp/[::1:7447"),
    ],
)
def test_a_malformed_endpoint_is_a_config_error_naming_it(
    robot_config: Callable[..., RobotConfig], field: str, endpoint: str
) -> None:
    """It used to pass `config check` and crash the plugin at every start (Zenoh parses
    endpoints only when the session opens)."""
    net = {"transport": "zenoh", "zenoh": {"allow": ["*"], field: [endpoint]}}
    with pytest.raises(ConfigError, match=rf"net\.zenoh\.{field}\[0\]: .*{re.escape(endpoint)}"):
        robot_config(net=net)


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/[::1]:0",
        "udp/robot-7.local:7447",
        "tcp/10.0.0.1:7447#iface=wlan0",
        "unixsock-stream//run/robotd/zenoh.sock",
    ],
)
def test_every_endpoint_the_config_takes_zenoh_takes(
    robot_config: Callable[..., RobotConfig], key_file: Path, endpoint: str
) -> None:
    from robotd.net.peers_plugin import PeersPlugin
    from robotd.net.zenoh import zenoh_config

    net = {
        "transport": "zenoh",
        "key_file": str(key_file),
        "zenoh": {"allow": ["*"], "connect": [endpoint]},
    }
    zenoh_config(PeersPlugin(robot_config(net=net)))
