"""The operator's station end to end: a simulated robot (the world's emulators on ptys, an
unchanged ``robotd --config`` daemon), ``robotd station`` in a subprocess, and a client
speaking the Foxglove protocol itself as the operator's Foxglove would.

A centre click makes the robot circle; teleop moves it and it stops after the last
message (the deadman; bench/station.py times it); a station with a wrong key gets no data
and moves nothing. The world's truth says whether the robot moved."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

from robotd.frames import Pose2D
from robotd.sim.emulators import Emulators, start_emulators
from robotd.sim.world import World
from tests.sim.support import QUIET, box_room
from tests.station.support_foxglove import FoxgloveClient
from tests.support import ROOT

KEY = "an operator key for the simulated station test\n"
WRONG = "a key the simulated robot was never told about\n"
START_S = 240.0
"""Daemon and station start, numba's first compile included (on a loaded 2-core machine)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def owner_only(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def robot_yaml(directory: Path, key_file: Path, operator_port: int) -> dict[str, Any]:
    return {
        "name": "lyon",
        "state_dir": str(directory / "state"),
        "devices": {
            "lidar": {"port": str(directory / "rplidar"), "model": "A1"},
            "base": {"port": str(directory / "kobuki")},
        },
        "slam": {
            "particles": 15,
            "maxUrange": 5.5,
            "maxRange": 12.0,
            "linearUpdate": 0.15,
            "angularUpdate": 0.15,
            "map_update_interval": 2.0,
            "xmin": -6.0,
            "ymin": -6.0,
            "xmax": 6.0,
            "ymax": 6.0,
        },
        "nav": {"circle_steps": 8},
        "net": {
            "listen_host": "127.0.0.1",
            "listen_port": free_port(),
            "operators": [{"name": "op", "key_file": str(key_file)}],
            "operator": {"listen_host": "127.0.0.1", "listen_port": operator_port},
        },
        "log": {"level": "info", "format": "json"},
    }


def station_yaml(key_file: Path, operator_port: int) -> dict[str, Any]:
    return {
        "name": "op",
        "key_file": str(key_file),
        "robots": [{"name": "lyon", "host": "127.0.0.1", "port": operator_port}],
        "foxglove": {"host": "127.0.0.1", "port": 0},
        "reconnect_min_s": 0.2,
        "reconnect_max_s": 1.0,
        "log": {"level": "info", "format": "json"},
    }


async def spawn(args: list[str], log: Path) -> asyncio.subprocess.Process:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log.open("wb") as out:
        return await asyncio.create_subprocess_exec(
            sys.executable, "-m", "robotd", *args,
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE, stderr=out,
            env=env, start_new_session=True,
        )  # fmt: skip


async def station_url(proc: asyncio.subprocess.Process, log: Path) -> str:
    assert proc.stdout is not None
    async with asyncio.timeout(START_S):
        line = (await proc.stdout.readline()).decode().strip()
    if not line.startswith("ws://"):
        tail = await asyncio.to_thread(log.read_text)
        pytest.fail(f"no address from the station: {tail[-2000:]}")
    return line


async def stop(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            async with asyncio.timeout(20):
                await proc.wait()
        except TimeoutError:
            proc.kill()
            await proc.wait()


@dataclass
class SimRobot:
    world: World
    emulators: Emulators
    daemon: asyncio.subprocess.Process
    operator_port: int
    folder: Path

    def pose(self) -> Pose2D:
        return self.world.pose_at(0, time.monotonic())

    async def station(self, key: str, name: str) -> tuple[asyncio.subprocess.Process, str]:
        key_file = owner_only(self.folder / f"{name}.key", key)
        cfg = self.folder / f"{name}.yaml"
        cfg.write_text(yaml.safe_dump(station_yaml(key_file, self.operator_port)))
        log = self.folder / f"{name}.log"
        proc = await spawn(["station", "--config", str(cfg)], log)
        return proc, await station_url(proc, log)


def warm_world() -> World:
    """The world with its numba kernels compiled (scene checks, ray caster, physics), off
    the event loop: the emulators then step it in the loop as the launcher's do."""
    t0 = time.monotonic()
    world = World(box_room(), 1, params=QUIET, seed=3, t0=t0)
    world.compile_kernels()
    return world


@pytest.fixture
async def sim_robot(tmp_path: Path) -> AsyncIterator[SimRobot]:
    world = await asyncio.to_thread(warm_world)
    folder = tmp_path / "lyon"
    folder.mkdir()
    emulators = await start_emulators(world, [folder])
    operator_port = free_port()
    key_file = owner_only(tmp_path / "op.key", KEY)
    cfg = folder / "robotd.yaml"
    cfg.write_text(yaml.safe_dump(robot_yaml(folder, key_file, operator_port)))
    daemon = await spawn(["--config", str(cfg)], folder / "daemon.log")
    try:
        yield SimRobot(world, emulators, daemon, operator_port, tmp_path)
    finally:
        await stop(daemon)
        await emulators.stop()
        world.close()


def report_of(client: FoxgloveClient) -> dict[str, Any]:
    return (client.latest("/lyon/status") or {}).get("report") or {}


async def wait_still(robot: SimRobot) -> Pose2D:
    """The robot's pose once it has stopped moving (two reads 0.3 s apart agree)."""
    before = robot.pose()
    while True:
        await asyncio.sleep(0.3)
        now = robot.pose()
        if now.is_close(before, 1e-4):
            return now
        before = now


@pytest.mark.e2e
@pytest.mark.timeout(900)
async def test_the_operator_clicks_drives_and_a_wrong_key_moves_nothing(
    sim_robot: SimRobot,
) -> None:
    robot = sim_robot
    station, url = await robot.station(KEY, "station")
    client = await FoxgloveClient.connect(url)
    try:
        async with asyncio.timeout(START_S):
            await client.subscribe("/lyon/status")
            await client.until(lambda: report_of(client).get("pose"))
        start = robot.pose()

        # The 3D panel's click on the scene centre, in the robot's map frame.
        cx, cy = robot.world.center_in_map(0)
        point = await client.advertise("/lyon/clicked_point", "geometry_msgs/PointStamped")
        await client.publish(point, {"header": {"stamp": {"sec": 0, "nsec": 0},
                                                "frame_id": "lyon/map"},
                                     "point": {"x": cx, "y": cy, "z": 0.0}})  # fmt: skip
        async with asyncio.timeout(180):
            await client.until(lambda: report_of(client).get("center"))
            # It circles: θ grows along its circle of radius d about the centre.
            await client.until(lambda: abs(report_of(client).get("theta") or 0.0) > 0.3)
        assert report_of(client)["d"] == pytest.approx(1.5, abs=0.3)
        assert math.hypot(robot.pose().x - start.x, robot.pose().y - start.y) > 0.2

        # Teleop: the panel's Twist at 10 Hz for 1.5 s, then nothing (released).
        teleop = await client.advertise("/lyon/cmd_vel", "geometry_msgs/Twist")
        before = robot.pose()
        twist = {"linear": {"x": 0.1, "y": 0.0, "z": 0.0},
                 "angular": {"x": 0.0, "y": 0.0, "z": 0.5}}  # fmt: skip
        for _ in range(15):
            await client.publish(teleop, twist)
            await asyncio.sleep(0.1)
        async with asyncio.timeout(30):
            held = await wait_still(robot)
        turned = abs(math.remainder(held.theta - before.theta, 2 * math.pi))
        assert turned > 0.2  # it was driven by hand
        assert math.hypot(held.x - before.x, held.y - before.y) > 0.05
        await asyncio.sleep(2.0)
        assert robot.pose().is_close(held, 1e-3)  # and stays where it stopped: no mission
        async with asyncio.timeout(10):
            await client.until(lambda: report_of(client).get("nav_state") == "stopped")

        # A station whose key this robot does not know: no data, no motion.
        intruder, bad_url = await robot.station(WRONG, "intruder")
        bad = await FoxgloveClient.connect(bad_url)
        try:
            async with asyncio.timeout(60):
                await bad.subscribe("/lyon/status")
                await bad.until(lambda: "refused" in (bad.latest("/lyon/status") or {})
                                .get("link", ""))  # fmt: skip
            bad_teleop = await bad.advertise("/lyon/cmd_vel", "geometry_msgs/Twist")
            bad_point = await bad.advertise("/lyon/clicked_point", "geometry_msgs/PointStamped")
            forward = {"linear": {"x": 0.2, "y": 0.0, "z": 0.0},
                       "angular": {"x": 0.0, "y": 0.0, "z": 0.5}}  # fmt: skip
            for _ in range(15):
                await bad.publish(bad_teleop, forward)
                await asyncio.sleep(0.1)
            await bad.publish(bad_point, {"header": {"frame_id": "lyon/map"},
                                          "point": {"x": 0.0, "y": 0.0, "z": 0.0}})  # fmt: skip
            async with asyncio.timeout(30):
                await bad.until(lambda: "not delivered" in bad.status_text())
            await asyncio.sleep(1.0)
            assert robot.pose().is_close(held, 1e-3)
            assert bad.latest("/lyon/status")["report"] is None
            assert not any(t.startswith("/lyon/") and t != "/lyon/status" for t in bad.channels)
            assert report_of(client)["center"] == pytest.approx([cx, cy])
        finally:
            await bad.close()
            await stop(intruder)
    finally:
        await client.close()
        await stop(station)
