"""The operator link: its handshake and bodies (pure), and the robot's ``operator`` plugin
against the station's RobotLink over loopback TCP."""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.config import ConfigError, RobotConfig
from robotd.frames import FrameTree, Pose2D
from robotd.limits import LimitsConfig
from robotd.messages import (
    CENTER,
    CMD_VEL,
    FRAMES,
    MAP,
    MERGE,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    OPERATOR_LINKS,
    SCAN,
    Frames,
    MergeResult,
    NavState,
    NavStatus,
    OccupancyGrid,
    Scan,
    VelocitySource,
)
from robotd.net.operator import OPERATOR_CREDENTIALS, operator_key_path, scan_report
from robotd.net.operator_plugin import OperatorPlugin
from robotd.net.wire.base import (
    PROTOCOL_VERSION,
    TAG_BYTES,
    BadMac,
    InvalidMessage,
    Limits,
    MsgType,
    ProtocolError,
    ReplayError,
)
from robotd.net.wire.framing import _tag, encode_frame
from robotd.net.wire.operator_bodies import (
    Ack,
    CenterCommand,
    GoalCommand,
    Mission,
    PeerLink,
    Report,
    ScanReport,
    StopCommand,
    Subscribe,
    TeleopCommand,
    Welcome,
)
from robotd.net.wire.peer_bodies import Hello
from robotd.net.wire.sessions import OperatorInbound, OperatorOutbound, operator_link_key
from robotd.plugins import PluginContext
from robotd.station.link import LinkDown
from tests.station.support import KEY, OTHER, Robot, grid, open_link, operator_robot

LIMITS = Limits(
    max_frame_bytes=256 * 1024, max_entries=8, bounds=LimitsConfig(max_map_cells=300 * 300)
)
R_NONCE = bytes(range(16))
S_NONCE = bytes(range(16, 32))


def report(seq: int = 1) -> Report:
    return Report(
        seq=seq,
        nav_state="moving",
        d=1.5,
        theta=0.25,
        goal_id=7,
        reason="circle",
        center=(0.5, -0.25),
        pose=Pose2D(1.0, 2.0, 0.5),
        depart=Pose2D(1.5, 0.0, math.pi / 2),
        slam_updates=12,
        slam_dropped=1,
        map_version=3,
        merge_current={"nevers": 1.25},
        merges_tried=4,
        merge_accepted=True,
        depart_owner="lyon",
        mission=Mission(2, 8, False, ""),
        peers={"nevers": PeerLink(0.4, True), "auckland": PeerLink(None, False)},
        faults=("bumper: centre",),
        teleop=False,
    )


def handshake(
    operators: dict[str, bytes] | None = None, key: bytes = KEY
) -> tuple[OperatorInbound, OperatorOutbound]:
    robot = OperatorInbound(operators or {"op": KEY}, "lyon", R_NONCE, LIMITS)
    station = OperatorOutbound(key, "op", "lyon", S_NONCE, LIMITS)
    hello, envs = station.feed(robot.challenge())
    assert hello is not None
    assert envs == []
    (env,) = robot.feed(hello)
    assert isinstance(env.body, Hello)
    assert robot.operator == "op"
    _, envs = station.feed(robot.welcome())
    assert station.ready
    assert envs == []
    return robot, station


def test_handshake_then_commands_and_reports_round_trip() -> None:
    robot, station = handshake()
    cmds = [
        Subscribe(1, True, False),
        CenterCommand(2, 1.25, -0.5),
        GoalCommand(3, 1.5, -2.0, 0.1, -1),
        StopCommand(4),
        TeleopCommand(5, 0.2, -0.4),
    ]
    got = robot.feed(b"".join(station.seal(c) for c in cmds))
    assert [e.body for e in got] == cmds
    scan = Scan(0.0, *scan_arrays(), 0.15, 12.0, 0.2)
    bodies = [report(), Ack(2, True), Ack(3, False, "'d' out of range"), scan_report(1, scan)]
    _, envs = station.feed(b"".join(robot.seal(b) for b in bodies))
    assert [e.body for e in envs][:3] == bodies[:3]
    assert envs[3].body.ranges_mm == bodies[3].ranges_mm  # type: ignore[union-attr]


def scan_arrays() -> tuple[Any, Any, Any, Any]:
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    ranges = np.full(360, 2.5)
    valid = np.ones(360, bool)
    valid[::10] = False
    return angles, ranges, valid, np.full(360, 40, np.uint8)


def test_scan_report_marks_invalid_samples_and_rounds_to_millimetres() -> None:
    scan = Scan(0.0, *scan_arrays(), 0.15, 12.0, 0.2)
    mm = np.frombuffer(scan_report(1, scan).ranges_mm, "<u2")
    assert mm[0] == 0
    assert mm[1] == 2500
    assert np.count_nonzero(mm == 0) == 36


def test_a_station_with_another_key_gets_no_welcome() -> None:
    robot = OperatorInbound({"op": KEY}, "lyon", R_NONCE, LIMITS)
    station = OperatorOutbound(OTHER, "op", "lyon", S_NONCE, LIMITS)
    hello, _ = station.feed(robot.challenge())
    assert hello is not None
    with pytest.raises(BadMac):
        robot.feed(hello)
    assert robot.operator is None
    with pytest.raises(ProtocolError):
        robot.seal(report())


def test_the_operator_name_must_match_its_key() -> None:
    robot = OperatorInbound({"op": KEY, "other": OTHER}, "lyon", R_NONCE, LIMITS)
    station = OperatorOutbound(OTHER, "op", "lyon", S_NONCE, LIMITS)  # other's key, op's name
    hello, _ = station.feed(robot.challenge())
    assert hello is not None
    with pytest.raises(ProtocolError):
        robot.feed(hello)


def test_frames_of_another_connection_do_not_open_on_this_one() -> None:
    _, station1 = handshake()
    recorded = station1.seal(StopCommand(1)) + station1.seal(CenterCommand(2, 0.0, 0.0))
    robot2 = OperatorInbound({"op": KEY}, "lyon", bytes(16), LIMITS)
    station2 = OperatorOutbound(KEY, "op", "lyon", bytes(range(1, 17)), LIMITS)
    hello, _ = station2.feed(robot2.challenge())
    assert hello is not None
    robot2.feed(hello)
    with pytest.raises(BadMac):
        robot2.feed(recorded)
    # ... and an old hello does not answer a new challenge.
    robot3 = OperatorInbound({"op": KEY}, "lyon", bytes(range(2, 18)), LIMITS)
    with pytest.raises(ReplayError):
        robot3.feed(hello)


def test_a_recorded_robot_cannot_welcome_a_new_station() -> None:
    robot, _ = handshake()
    recorded = robot.seal(report(5))
    station2 = OperatorOutbound(KEY, "op", "lyon", bytes(range(40, 56)), LIMITS)
    station2.feed(OperatorInbound({"op": KEY}, "lyon", R_NONCE, LIMITS).challenge())
    with pytest.raises(BadMac):
        station2.feed(recorded)


def test_replayed_and_reflected_frames_are_refused() -> None:
    robot, station = handshake()
    frame = station.seal(StopCommand(1))
    robot.feed(frame)
    with pytest.raises(ReplayError):
        robot.feed(frame)
    robot2, station2 = handshake()
    with pytest.raises((ProtocolError, BadMac)):
        station2.feed(robot2.seal(Welcome(S_NONCE)))  # a second welcome
    robot3, _ = handshake()
    with pytest.raises(ProtocolError):  # a robot's report sent back to it
        robot3.feed(robot3.seal(report()))


def test_the_fleet_protocol_does_not_open_the_operator_link() -> None:
    robot = OperatorInbound({"op": KEY}, "lyon", R_NONCE, LIMITS)
    fleet_hello = encode_frame(KEY, "op", "lyon", 0, Hello(S_NONCE, R_NONCE), LIMITS)
    with pytest.raises(BadMac):
        robot.feed(fleet_hello)


@pytest.mark.parametrize(
    ("mtype", "body"),
    [
        (MsgType.CENTER_CMD, [1, float("nan"), 0.0]),
        (MsgType.CENTER_CMD, [1, 1e9, 0.0]),
        (MsgType.GOAL_CMD, [1, 1.0, 0.0, None, 2]),
        (MsgType.GOAL_CMD, [1, 1.0, 0.0, 99.0, 0]),
        (MsgType.TELEOP_CMD, [1, True, 0.0]),
        (MsgType.TELEOP_CMD, [1, 0.1]),
        (MsgType.SUBSCRIBE, [1, 1, 0]),
        (MsgType.STOP_CMD, [-1]),
    ],
)
def test_bad_commands_are_invalid(mtype: MsgType, body: list[Any]) -> None:
    robot, _ = handshake()
    payload = [PROTOCOL_VERSION, int(mtype), "op", "lyon", 1, body]
    raw = msgpack.packb(payload, use_bin_type=True)
    link_key = operator_link_key(KEY, R_NONCE, S_NONCE)
    frame = struct.pack(">I", len(raw) + TAG_BYTES) + raw + _tag(link_key, raw)
    with pytest.raises(InvalidMessage):
        robot.feed(frame)


def test_what_a_robot_sends_is_checked_before_it_goes() -> None:
    robot, _ = handshake()
    with pytest.raises(InvalidMessage):
        robot.seal(vars_report(d=float("inf")))
    with pytest.raises(InvalidMessage):
        robot.seal(vars_report(faults=tuple(f"f{i}" for i in range(40))))


def vars_of(r: Report, **changes: Any) -> dict[str, Any]:
    fields = {name: getattr(r, name) for name in Report.__dataclass_fields__}
    fields.update(changes)
    return fields


def vars_report(**changes: Any) -> Report:
    return Report(**vars_of(report(), **changes))


# --- the plugin and the station's link over loopback ----------------------------------------


@pytest.fixture
async def robot(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> AsyncIterator[Robot]:
    async with operator_robot(tmp_path, robot_config, make_ctx) as r:
        yield r


async def test_a_station_gets_reports_maps_and_scans_and_its_commands_act(
    tmp_path: Path, robot: Robot
) -> None:
    bus = robot.bus
    tree = FrameTree().with_edge("map", "base_link", Pose2D(0.5, 0.25, 0.1))
    bus.publish(FRAMES, Frames(time.monotonic(), tree))
    bus.publish(NAV_STATUS, NavStatus(time.monotonic(), NavState.MOVING, 1.2, 0.3, 4, "circle"))
    bus.publish(MAP, grid(3))
    merge = MergeResult(time.monotonic(), True, {"nevers": 0.5}, {}, "similarity", "", 1.0,
                        {"nevers": 0.5}, "lyon")  # fmt: skip
    bus.publish(MERGE, merge)
    link, task, received = await open_link(tmp_path, robot, maps=True, scans=True)
    centers = bus.subscribe(CENTER, "queue")
    goals = bus.subscribe(NAV_GOAL, "queue")
    stops = bus.subscribe(NAV_STOP, "queue")
    velocities = bus.subscribe(CMD_VEL, "queue")
    try:
        async with asyncio.timeout(10):
            first = await link.wait_report()
        assert first.nav_state == "moving"
        assert first.d == pytest.approx(1.2)
        assert first.pose is not None
        assert first.pose.is_close(Pose2D(0.5, 0.25, 0.1))
        assert first.merge_current == {"nevers": 0.5}
        assert first.map_version == 3
        scan = Scan(time.monotonic(), *scan_arrays(), 0.15, 12.0, 0.2)
        m = await received.first(OccupancyGrid)
        bus.publish(SCAN, scan)
        await received.first(ScanReport)
        assert m.version == 3
        assert np.array_equal(m.data, grid(3).data)
        assert (await link.center(1.0, -0.5)).ok
        assert (await centers.get()).x == 1.0
        ack = await link.goal(1.5, 0.5, None, 1)
        assert ack.ok
        g = await goals.get()
        assert (g.d, g.theta, g.direction) == (1.5, 0.5, 1)
        refused = await link.goal(0.01, 0.0, None, 0)
        assert not refused.ok
        assert "'d'" in refused.error
        link.teleop(5.0, -0.3)  # clamped to teleop_max_v
        v = await velocities.get()
        assert v.source is VelocitySource.TELEOP
        assert v.v == pytest.approx(0.3)
        assert "teleop" in (await stops.get()).reason
        assert (await link.stop()).ok
        assert "operator" in (await stops.get()).reason
        zero = await velocities.get()
        assert zero.source is VelocitySource.TELEOP
        assert zero.v == 0.0
    finally:
        await cancel_and_wait(task)


async def test_the_stations_attached_and_what_sending_to_them_costs_are_published(
    tmp_path: Path, robot: Robot
) -> None:
    """``ctl status`` shows them: what a station costs the robot, measured where it is spent
    rather than guessed from the whole daemon's CPU on a shared machine."""
    bus = robot.bus
    bus.publish(MAP, grid(3))
    links = bus.subscribe(OPERATOR_LINKS, "queue")
    link, task, received = await open_link(tmp_path, robot, maps=True, scans=True)
    try:
        attached = await links.get()
        assert attached.stations == ("op",)
        await received.first(OccupancyGrid)
        assert (await link.stop()).ok
        later = await links.get()  # the next second's
        assert later.stations == ("op",)
        assert later.commands == {"StopCommand": 1}
        assert later.send_cpu_s > attached.send_cpu_s  # a map and reports, compressed and sealed
    finally:
        await cancel_and_wait(task)
    detached = await links.get()
    assert detached.stations == ()
    assert detached.send_cpu_s >= later.send_cpu_s


async def test_a_station_with_a_wrong_key_gets_nothing_and_moves_nothing(
    tmp_path: Path, robot: Robot
) -> None:
    link, task, received = await open_link(tmp_path, robot, key=OTHER)
    velocities = robot.bus.subscribe(CMD_VEL, "queue")
    centers = robot.bus.subscribe(CENTER, "queue")
    try:
        for _ in range(2):
            await robot.rejection("bad_mac")
        with pytest.raises(LinkDown):
            link.teleop(0.2, 0.0)
        with pytest.raises((LinkDown, TimeoutError)):
            await link.center(0.0, 0.0)
    finally:
        await cancel_and_wait(task)
    assert received == []
    assert link.report is None
    assert velocities.get_nowait() is None
    assert centers.get_nowait() is None
    assert robot.plugin.rejected["bad_mac"] >= 2


def test_an_operator_key_that_is_there_but_unusable_is_a_config_error(
    tmp_path: Path, robot_config: Callable[..., RobotConfig]
) -> None:
    short = tmp_path / "short.key"
    short.write_bytes(b"short")
    cfg = robot_config(net={"operators": [{"name": "op", "key_file": str(short)}]})
    with pytest.raises(ConfigError, match="operators"):
        OperatorPlugin(cfg)


def test_operators_are_unique(robot_config: Callable[..., RobotConfig], tmp_path: Path) -> None:
    entry = {"name": "op", "key_file": str(tmp_path / "k")}
    with pytest.raises(ConfigError, match="twice"):
        robot_config(net={"operators": [entry, entry]})


def test_a_stations_key_comes_as_a_systemd_credential_under_a_dynamic_user(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The service's dynamic user cannot read root's /etc/robotd/operators/operator.key; the
    unit hands the folder over (LoadCredential=operators:/etc/robotd/operators) and the
    plugin takes ``operators_operator.key`` from $CREDENTIALS_DIRECTORY, whose ACL mask
    shows group bits."""
    unreadable = tmp_path / "etc" / "operator.key"
    cfg = robot_config(net={"operators": [{"name": "op", "key_file": str(unreadable)}]})
    op = cfg.net.operators[0]
    assert operator_key_path(cfg, op, {}) == (unreadable, True)
    creds = tmp_path / "credentials"
    creds.mkdir()
    env = {"CREDENTIALS_DIRECTORY": str(creds)}
    assert operator_key_path(cfg, op, env) == (unreadable, True), "not handed over"
    handed = creds / f"{OPERATOR_CREDENTIALS}_operator.key"
    handed.write_bytes(KEY)
    handed.chmod(0o440)
    assert operator_key_path(cfg, op, env) == (handed, False)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert OperatorPlugin(cfg).keys == {"op": KEY}
