"""The station: its Foxglove server seen by a client speaking the protocol itself, the
panels' messages turned into commands to a robot's operator plugin, the fleet's frames,
the status table and the layout."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig, load_config
from robotd.frames import CENTER as CENTER_FRAME
from robotd.frames import FrameTree, Pose2D
from robotd.messages import (
    CENTER,
    CMD_VEL,
    FRAMES,
    MAP,
    NAV_GOAL,
    NAV_STATUS,
    NAV_STOP,
    Frames,
    NavState,
    NavStatus,
    OccupancyGrid,
    VelocitySource,
)
from robotd.net.wire.operator_bodies import Mission, PeerLink, Report
from robotd.plugins import PluginContext, get_logger
from robotd.station import panels
from robotd.station.config import load_station_config
from robotd.station.fleet import (
    FLEET_FRAME,
    common_rotations,
    fleet_tree,
    format_table,
    frame_of,
    goal_at,
    point_in,
    status_row,
)
from robotd.station.layout import station_layout
from robotd.station.server import Station, fleet_grid
from tests.station.support import KEY, OTHER, Robot, grid, operator_robot, station_config
from tests.station.support_foxglove import FoxgloveClient
from tests.support import ROOT

SHIPPED_ROBOTS = [ROOT / "configs" / f"{name}.yaml" for name in ("lyon", "nevers", "auckland")]


def report(**changes: Any) -> Report:
    fields: dict[str, Any] = {
        "seq": 1, "nav_state": "moving", "d": 1.5, "theta": 0.5, "goal_id": 1, "reason": "",
        "center": (1.0, 2.0), "pose": Pose2D(2.5, 2.0, 0.0), "depart": Pose2D(1.5, 0.0, math.pi),
        "slam_updates": 3, "slam_dropped": 0, "map_version": 1, "merge_current": None,
        "merges_tried": 0, "merge_accepted": None, "depart_owner": None,
        "mission": Mission(1, 8, False), "peers": {"nevers": PeerLink(0.5, True)},
        "faults": (), "teleop": False,
    }  # fmt: skip
    fields.update(changes)
    return Report(**fields)


# --- pure parts ---------------------------------------------------------------------------


def test_the_panels_shapes_are_understood() -> None:
    stamp = {"sec": 1, "nsec": 2}
    ros = {"header": {"stamp": stamp, "frame_id": "lyon/map"}, "point": {"x": 1, "y": 2, "z": 0}}
    fox = {"timestamp": stamp, "frame_id": "fleet", "point": {"x": 1.5, "y": -2, "z": 0}}
    assert panels.parse_point(json.dumps(ros).encode()) == panels.ClickedPoint("lyon/map", 1, 2)
    assert panels.parse_point(json.dumps(fox).encode()) == panels.ClickedPoint("fleet", 1.5, -2)
    twist = {"linear": {"x": 0.2, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": -0.5}}
    assert panels.parse_twist(json.dumps(twist).encode()) == panels.Twist(0.2, -0.5)
    stamped = {"header": {"frame_id": ""}, "twist": twist}
    assert panels.parse_twist(json.dumps(stamped).encode()) == panels.Twist(0.2, -0.5)
    goal = panels.parse_goal(b'{"d": 1.5, "theta_deg": 90, "direction": -1}')
    assert goal == panels.GoalRequest(1.5, math.pi / 2, None, -1)
    pose = {"header": {"frame_id": "lyon/center"},
            "pose": {"position": {"x": 0, "y": 1.5, "z": 0}, "orientation": {"w": 1}}}  # fmt: skip
    assert panels.parse_goal(json.dumps(pose).encode()) == panels.GoalPoint("lyon/center", 0, 1.5)
    assert panels.route("/lyon/cmd_vel") == ("lyon", "cmd_vel")


@pytest.mark.parametrize(
    ("kind", "data"),
    [
        ("clicked_point", b"not json"),
        ("clicked_point", b"[1, 2]"),
        ("clicked_point", b'{"point": {"x": "1", "y": 0}}'),
        ("clicked_point", b'{"point": {"x": NaN, "y": 0}}'),
        ("clicked_point", b'{"point": {"x": 1e400, "y": 0}}'),
        ("clicked_point", b'{"x": 1, "y": 2, "frame_id": 7}'),
        ("cmd_vel", b'{"linear": 3}'),
        ("cmd_vel", b'{"linear": {"x": 1e6}, "angular": {"z": 0}}'),
        ("goal", b'{"d": 1.5, "theta_deg": 90, "direction": 2}'),
        ("goal", b'{"d": true, "theta_deg": 90}'),
        ("goal", b"{}"),
        ("stop", b"x" * (panels.MAX_MESSAGE_BYTES + 1)),
        ("clicked_point", b"[" * 100000),
    ],
)
def test_bad_panel_messages_are_refused_with_a_reason(kind: str, data: bytes) -> None:
    with pytest.raises(panels.PanelError):
        panels.parse(kind, data)


def test_only_known_topics_route() -> None:
    for topic in ("/lyon/map", "lyon/cmd_vel", "/a/b/cmd_vel", "/" + "x" * 80 + "/stop"):
        with pytest.raises(panels.PanelError):
            panels.route(topic)


def test_the_common_frame_follows_the_merges_in_use() -> None:
    order = ["lyon", "nevers", "auckland"]
    assert common_rotations(order, {}) == (None, {})
    ref, rot = common_rotations(order, {"nevers": {"auckland": 0.5}, "auckland": {"nevers": -0.5}})
    assert ref == "nevers"
    assert rot == {"nevers": 0.0, "auckland": 0.5}
    ref, rot = common_rotations(order, {"lyon": {"nevers": 1.0}, "nevers": {"auckland": 0.5}})
    assert ref == "lyon"
    assert rot["auckland"] == pytest.approx(1.5)


def test_a_click_converts_into_the_robots_map_frame() -> None:
    reports = {
        "lyon": report(),
        "nevers": report(center=(-1.0, 0.0), merge_current={"lyon": math.pi / 2}),
        "auckland": report(center=None, pose=Pose2D(0.2, 0.1, 0.0)),
    }
    tree = fleet_tree(["lyon", "nevers", "auckland"], reports)
    # nevers is the reference: lyon's centre frame is turned by -90° in it.
    assert tree.lookup(FLEET_FRAME, frame_of("nevers", CENTER_FRAME)).is_close(Pose2D())
    x, y = point_in(tree, frame_of("lyon", "map"), FLEET_FRAME, 1.0, 0.0)
    assert (x, y) == pytest.approx((1.0, 2.0 - 1.0))  # (1, 0) in fleet = (0, -1) in lyon/center
    x, y = point_in(tree, frame_of("nevers", "map"), FLEET_FRAME, 0.5, 0.0)
    assert (x, y) == pytest.approx((-0.5, 0.0))
    assert point_in(tree, "auckland/map", "", 3.0, 4.0) == (3.0, 4.0)
    with pytest.raises(LookupError):
        point_in(tree, "auckland/map", FLEET_FRAME, 0.0, 0.0)  # not merged: not connected


def test_a_goal_point_is_d_and_theta_about_the_centre() -> None:
    d, theta = goal_at(report(depart=Pose2D(1.5, 0.0, math.pi)), 0.0, 2.0)
    assert d == pytest.approx(2.0)
    assert theta == pytest.approx(math.pi / 2)


def test_the_status_table_shows_state_place_merge_link_and_faults() -> None:
    rows = [
        status_row(
            "lyon", report(merge_current={"nevers": 0.2}, faults=("bumper: x",)), 0.2, "up", 2.0
        ),
        status_row("nevers", report(), 5.0, "up", 2.0),
        status_row("auckland", None, None, "down: refused", 2.0),
    ]
    text = format_table(rows)
    lines = text.splitlines()
    assert "merge in use" in lines[0]
    assert "nevers +11.5°" in lines[1]
    assert "bumper: x" in lines[1]
    assert "stale 5.0 s" in lines[2]
    assert "down: refused" in lines[3]


async def test_the_merged_map_turns_each_map_about_its_centre() -> None:
    data = np.full((40, 40), -1, np.int8)
    data[20:40, 20:22] = 100  # a wall along +y from the centre, in robot a's map
    a = OccupancyGrid(0.0, 0.05, Pose2D(-1.0, -1.0, 0.0), data)
    b = OccupancyGrid(0.0, 0.05, Pose2D(-1.0, -1.0, 0.0), data)
    merged = await asyncio.to_thread(
        fleet_grid, [("a", a, (0.0, 0.0), 0.0), ("b", b, (0.0, 0.0), -math.pi / 2)], 0.0
    )
    occ = merged.data == 100
    res, o = merged.resolution, merged.origin
    ys, xs = np.nonzero(occ)
    px, py = o.x + (xs + 0.5) * res, o.y + (ys + 0.5) * res
    # a's wall goes along +y; b's, turned by -90°, along +x.
    assert np.any((px > 0.3) & (abs(py) < 0.1))
    assert np.any((py > 0.3) & (abs(px) < 0.1))
    assert not np.any((px < -0.3) & (abs(py) < 0.1))


def test_the_shipped_layout_is_the_generated_one() -> None:
    shipped = json.loads((ROOT / "deploy" / "foxglove" / "station-layout.json").read_text())
    assert shipped == station_layout(["lyon", "nevers", "auckland"])
    config = shipped["configById"]
    assert config["3D!lyon"]["publish"]["pointTopic"] == "/lyon/clicked_point"
    assert config["Teleop!lyon"]["publishRate"] >= 4.0  # faster than the 0.5 s deadman


# --- the station over real sockets --------------------------------------------------------


@pytest.fixture
async def robot(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> AsyncIterator[Robot]:
    async with operator_robot(tmp_path, robot_config, make_ctx) as r:
        yield r


@pytest.fixture
async def station_factory(tmp_path: Path) -> AsyncIterator[Callable[..., Any]]:
    tasks: list[asyncio.Task[None]] = []
    clients: list[FoxgloveClient] = []

    async def start(robot: Robot, key: bytes = KEY) -> tuple[Station, FoxgloveClient]:
        assert robot.plugin.port is not None
        folder = tmp_path / f"station{len(tasks)}"
        folder.mkdir()
        cfg = station_config(folder, robot.plugin.port, key)
        cfg = cfg.model_copy(update={"foxglove": cfg.foxglove.model_copy(update={"port": 0})})
        station = Station(cfg, key, get_logger("station"))
        tasks.append(asyncio.create_task(station.run(), name="test.station"))
        async with asyncio.timeout(20):
            await station.listening.wait()
        client = await FoxgloveClient.connect(station.url)
        clients.append(client)
        return station, client

    yield start
    for client in clients:
        await client.close()
    for task in tasks:
        await cancel_and_wait(task)


def publish_robot_state(robot: Robot) -> None:
    now = time.monotonic()
    tree = FrameTree().with_edge("map", "base_link", Pose2D(0.5, 0.25, 0.0))
    robot.bus.publish(FRAMES, Frames(now, tree))
    robot.bus.publish(NAV_STATUS, NavStatus(now, NavState.IDLE))
    robot.bus.publish(MAP, grid(2))


async def test_panels_drive_a_robot_through_the_station(
    robot: Robot, station_factory: Callable[..., Any]
) -> None:
    publish_robot_state(robot)
    centers = robot.bus.subscribe(CENTER, "queue")
    goals = robot.bus.subscribe(NAV_GOAL, "queue")
    stops = robot.bus.subscribe(NAV_STOP, "queue")
    velocities = robot.bus.subscribe(CMD_VEL, "queue")
    station, client = await station_factory(robot)
    assert "clientPublish" in client.info["capabilities"]
    assert client.info["supportedEncodings"] == ["json"]
    async with asyncio.timeout(30):
        for topic in ("/lyon/status", "/lyon/map", "/tf", "/fleet/status", "/lyon/pose"):
            await client.subscribe(topic)
        await client.until(lambda: (client.latest("/lyon/status") or {}).get("report"))
        await client.until(lambda: client.messages.get("/lyon/map"))
        await client.until(lambda: client.messages.get("/lyon/pose"))
        rows = (await client.until(lambda: client.latest("/fleet/status")))["robots"]
        assert rows[0]["robot"] == "lyon"

        # The 3D panel's click, as Lichtblick sends it (PointStamped), in lyon's map frame.
        point = await client.advertise("/lyon/clicked_point", "geometry_msgs/PointStamped")
        stamp = {"sec": 0, "nsec": 0}
        await client.publish(point, {"header": {"stamp": stamp, "frame_id": "lyon/map"},
                                     "point": {"x": 1.0, "y": 0.5, "z": 0.0}})  # fmt: skip
        c = await centers.get()
        assert (c.x, c.y) == (1.0, 0.5)
        await client.until(lambda: "acknowledged" in client.status_text())
        # Once lyon's centre is in its reports, a click in its centre frame (Foxglove's
        # Point3InFrame) lands in its map frame.
        await client.until(
            lambda: ((client.latest("/lyon/status") or {}).get("report") or {}).get("center")
        )
        await client.publish(point, {"timestamp": stamp, "frame_id": "lyon/center",
                                     "point": {"x": 0.5, "y": 0.0, "z": 0.0}})  # fmt: skip
        c = await centers.get()
        assert (c.x, c.y) == pytest.approx((1.5, 0.5))

        goal = await client.advertise("/lyon/goal", "robotd/Goal")
        await client.publish(goal, {"d": 1.2, "theta_deg": 45})
        g = await goals.get()
        assert g.d == pytest.approx(1.2)
        assert g.theta == pytest.approx(math.pi / 4)
        await client.publish(goal, {"d": 99.0, "theta_deg": 0})
        await client.until(lambda: "lyon refused goal" in client.status_text())

        teleop = await client.advertise("/lyon/cmd_vel", "geometry_msgs/Twist")
        await client.publish(teleop, {"linear": {"x": 0.1, "y": 0, "z": 0},
                                      "angular": {"x": 0, "y": 0, "z": 0.2}})  # fmt: skip
        v = await velocities.get()
        assert v.source is VelocitySource.TELEOP
        assert (v.v, v.omega) == pytest.approx((0.1, 0.2))
        assert "teleop" in (await stops.get()).reason

        stop_all = await client.advertise("/fleet/stop", "std_msgs/Empty")
        await client.publish(stop_all, {})
        assert "operator" in (await stops.get()).reason
        assert (await velocities.get()).v == 0.0  # the stop ends teleop at once

        bad = await client.advertise("/ghost/cmd_vel", "geometry_msgs/Twist")
        await client.publish(bad, {"linear": {"x": 0.1}, "angular": {"z": 0}})
        await client.publish(point, {"header": {"frame_id": "lyon/map"}, "point": {"x": "a"}})
        await client.until(lambda: "no robot named 'ghost'" in client.status_text())
        await client.until(lambda: "must be a number" in client.status_text())
    assert station.outcomes["invalid"] >= 2
    assert centers.get_nowait() is None
    assert velocities.get_nowait() is None


async def test_a_station_with_a_wrong_key_gets_no_data_and_moves_nothing(
    robot: Robot, station_factory: Callable[..., Any]
) -> None:
    publish_robot_state(robot)
    velocities = robot.bus.subscribe(CMD_VEL, "queue")
    centers = robot.bus.subscribe(CENTER, "queue")
    stops = robot.bus.subscribe(NAV_STOP, "queue")
    _, client = await station_factory(robot, OTHER)
    async with asyncio.timeout(30):
        await client.subscribe("/lyon/status")
        teleop = await client.advertise("/lyon/cmd_vel", "geometry_msgs/Twist")
        point = await client.advertise("/lyon/clicked_point", "geometry_msgs/PointStamped")
        await client.until(
            lambda: "refused" in (client.latest("/lyon/status") or {}).get("link", "")
        )
        for _ in range(3):
            await client.publish(teleop, {"linear": {"x": 0.2}, "angular": {"z": 0.0}})
        await client.publish(point, {"header": {"frame_id": "lyon/map"},
                                     "point": {"x": 0.0, "y": 0.0}})  # fmt: skip
        await client.until(lambda: "not delivered" in client.status_text())
    assert client.latest("/lyon/status")["report"] is None
    assert "/lyon/map" not in client.channels
    assert "/lyon/scan" not in client.channels
    assert velocities.get_nowait() is None
    assert centers.get_nowait() is None
    assert stops.get_nowait() is None
    assert robot.plugin.rejected["bad_mac"] >= 1


def test_the_shipped_station_config_names_the_shipped_fleet() -> None:
    """configs/station.yaml reaches every shipped robot at its operator port, under the name
    each robot's net.operators admits."""
    station = load_station_config(ROOT / "configs" / "station.yaml")
    robots = {cfg.name: cfg for cfg in (load_config(path, environ={}) for path in SHIPPED_ROBOTS)}
    assert [r.name for r in station.robots] == list(robots)
    for address in station.robots:
        robot = robots[address.name]
        assert address.port == robot.net.operator.listen_port
        assert station.name in [o.name for o in robot.net.operators]
    assert station.resolve(station.key_file) == ROOT / "configs" / "operator.key"
    assert station.foxglove.host == "127.0.0.1"
