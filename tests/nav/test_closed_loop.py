"""Navigation through the real pipeline: the simulated world behind byte-exact RPLidar and
Kobuki emulators on ptys, and a daemon running the real plugins (drivers, SLAM, the centre
broadcaster, nav, safety, planner) on them. Faults are injected from outside, as a user
would: a lidar unplugged (its pty vanishes) and plugged back in.

Speed figures (time to standstill, time to move again) come from the simulator's fault
runs; here only behaviour, read from the world's ground truth.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.daemon import Daemon
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import MISSION, NAV_STATUS, MissionStatus, NavState, NavStatus
from robotd.sim.emulators import Emulators, start_emulators
from robotd.sim.world import World
from tests.sim.support import QUIET, box_room

PIPELINE = ["kobuki", "rplidar", "slam", "safety", "center", "nav", "planner"]
LIVENESS_S = 120.0
"""Bound on any wait below, so a broken pipeline fails instead of hanging (not a speed test)."""


@dataclass
class Mission:
    """One robot's world, emulators and daemon; what it published, in order."""

    world: World
    emulators: Emulators
    daemon: Daemon
    statuses: list[NavStatus]
    missions: list[MissionStatus]
    news: asyncio.Condition
    """Notified at every navigation status (10 Hz)."""

    def truth(self) -> Pose2D:
        return self.world.pose(0)

    async def until(self, done: Callable[[], bool]) -> None:
        async with asyncio.timeout(LIVENESS_S), self.news:
            await self.news.wait_for(done)

    async def moved(self, metres: float) -> None:
        """Until the robot has truly moved this far from where it is now."""
        start = self.truth()
        await self.until(lambda: math.hypot(*_delta(start, self.truth())) >= metres)


def _delta(a: Pose2D, b: Pose2D) -> tuple[float, float]:
    return b.x - a.x, b.y - a.y


@contextlib.asynccontextmanager
async def mission(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], **nav: Any
) -> AsyncIterator[Mission]:
    t0 = asyncio.get_running_loop().time()
    world = await asyncio.to_thread(World, box_room(), 1, params=QUIET, seed=3, t0=t0)
    # Compile the world's kernels (ray casting, physics) before any clock matters.
    await asyncio.to_thread(world.compile_kernels)
    directory = tmp_path / "lyon"
    directory.mkdir()
    emulators = await start_emulators(world, [directory])
    robot = robot_config(
        pipeline=PIPELINE,
        critical=["safety", "kobuki"],
        devices={
            "lidar": {"port": str(directory / "rplidar")},
            # A short calibration stand: the mission still waits for it, not for long.
            "base": {"port": str(directory / "kobuki"), "gyro_calibration_s": 1.0},
        },
        slam={"particles": 5, "linearUpdate": 0.15, "angularUpdate": 0.15},
        nav={"center": list(world.center_in_map(0)), "circle_steps": 8, **nav},
    )
    daemon = Daemon.from_config(robot)
    statuses = daemon.bus.subscribe(NAV_STATUS, "queue", maxsize=100_000)
    missions = daemon.bus.subscribe(MISSION, "queue", maxsize=1000)
    run = Mission(world, emulators, daemon, [], [], asyncio.Condition())

    async def collect() -> None:
        while True:
            status = await statuses.get()
            async with run.news:
                run.statuses.append(status)
                while (m := missions.get_nowait()) is not None:
                    run.missions.append(m)
                run.news.notify_all()

    tasks = [
        asyncio.create_task(daemon.run(), name="test.daemon"),
        asyncio.create_task(collect(), name="test.collect"),
    ]
    try:
        yield run
    finally:
        daemon.request_stop("test over")
        await asyncio.wait_for(asyncio.shield(tasks[0]), 30.0)
        await cancel_and_wait(*tasks)
        await emulators.stop()
        world.close()


@pytest.mark.timeout(600)
async def test_a_blind_robot_stops_waits_and_goes_on_when_the_lidar_is_back(
    tmp_path: Path, robot_config: Callable[..., RobotConfig]
) -> None:
    """Issue 13: lidar unplugged for 6 s, the robot spun 441° in place and its planner began
    a detour. Now it holds still, turning included, does not detour, and drives on once
    the lidar is plugged back in."""
    async with mission(tmp_path, robot_config) as run:
        await run.until(lambda: any(s.state is NavState.MOVING for s in run.statuses))
        await run.moved(0.2)
        lidar_port = run.emulators.ports[0]
        lidar_port.vanish()
        unplugged = len(run.statuses)
        before = run.truth()
        await asyncio.sleep(6.0)  # the fault's length, as in the issue
        blind = run.statuses[unplugged:]
        after = run.truth()
        lidar_port.reappear()
        await run.moved(0.1)
    turned = abs(math.degrees(wrap_angle(after.theta - before.theta)))
    assert turned <= 5.0
    assert math.hypot(*_delta(before, after)) < 0.1
    assert any(s.state is NavState.WAITING and s.reason.startswith("blind") for s in blind)
    assert all(s.state is not NavState.BLOCKED for s in run.statuses)
    assert run.missions
    assert all(m.detours == 0 for m in run.missions)
