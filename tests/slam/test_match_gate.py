"""A scan match is not believed when it strays far from the wheels (robotd/slam/scanmatch.py
``strays``, ``slam.match_gate``).

The fixture is the failure it was found on: robot nevers of ``robotd sim --suite
hall_large-4r-s32`` (an 11 x 10 m hall, maxUrange 5 m). Its first two filter updates, as
the SLAM front end prepared them (deskewed, in base_link): the scan at the start and the
scan after the first metre. The second scan sees the bottom wall farther along than the
first one mapped, and a wall the map does not have yet; the hill climb walked 0.73 m back
along the wall, and SLAM stayed 0.7 m off for the rest of the mission.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import ODOM, SCAN, SLAM_STATUS, Odometry, Scan
from robotd.plugins import PluginContext
from robotd.slam.config import SlamConfig
from robotd.slam.plugin import SlamPlugin
from robotd.slam.rbpf import Rbpf
from robotd.slam.scanmatch import STRAY_FLOOR_M, strays
from tests.slam.support_world import cast, loop_path, noisy_odometry, scan_angles

FIXTURE = Path(__file__).parent / "data" / "hall_large_first_metre.npz"


def hall_filter(gate: float) -> tuple[Rbpf, np.ndarray]:
    """The hall's filter after its two updates (the live run's settings), and the
    odometry pose of the second."""
    data = np.load(FIXTURE)
    cfg = SlamConfig(particles=30, maxUrange=5.0, maxRange=12.0, match_gate=gate)
    slam = Rbpf(cfg, gyro_heading=True)
    for k, stamp in enumerate(data["stamps"]):
        info = slam.process(float(stamp), data["odom"][k], data[f"angles{k}"], data[f"ranges{k}"])
        assert info.processed
    return slam, data["odom"][-1]


def test_without_the_gate_the_hall_match_walks_back_along_the_wall() -> None:
    slam, odom = hall_filter(gate=0.0)
    assert np.hypot(*(slam.best_pose()[:2] - odom[:2])) > 0.5


def test_with_the_gate_the_hall_pose_stays_with_the_wheels() -> None:
    slam, odom = hall_filter(gate=4.0)
    assert np.hypot(*(slam.best_pose()[:2] - odom[:2])) < 0.1


def test_where_the_room_holds_the_pose_no_match_is_refused() -> None:
    """A room with corners and odometry 3 % long and 4 % over-turned (the filter tests'
    loop, whose odometry drifts over half a metre in one lap): every match the filter
    makes to correct it is within the gate."""
    truth = loop_path(64)
    odom = noisy_odometry(truth, 3)
    angles = scan_angles(180)
    rng = np.random.default_rng(7)
    slam = Rbpf(SlamConfig(particles=8, seed=1, linearUpdate=0.0, angularUpdate=0.0,
                           maxUrange=10.0, maxRange=12.0))  # fmt: skip
    refused = 0
    for k, (p, o) in enumerate(zip(truth, odom, strict=True)):
        ranges = cast(p, angles) + rng.normal(0.0, 0.01, angles.shape)
        refused += slam.process(0.2 * k, o, angles, ranges).strayed
    assert refused == 0


@pytest.mark.parametrize(
    ("peak", "expected"),
    [
        ((1.0 + 0.39, 0.0), False),  # 3.9 sigma along the motion
        ((1.0 + 0.41, 0.0), True),
        ((1.0, 0.19), False),  # 3.8 sigma across
        ((1.0, 0.21), True),
        ((1.0 + 0.3, 0.15), True),  # 3 and 3 sigma: 4.2 together
    ],
)
def test_strays_counts_sigmas_in_the_frame_of_the_pose_before_the_step(
    peak: tuple[float, float], expected: bool
) -> None:
    heading = math.radians(30.0)
    c, s = math.cos(heading), math.sin(heading)
    prev = np.array([2.0, -1.0, heading])
    sigma = np.array([0.1, 0.05, 0.01])  # 4 sigma across is 0.2 m: beyond the floor

    def moved(along: float, across: float) -> np.ndarray:
        return np.array([2.0 + c * along - s * across, -1.0 + s * along + c * across, heading])

    guess, match = moved(1.0, 0.0), moved(*peak)
    assert strays(prev, guess, match, sigma, 4.0) is expected
    assert strays(prev, guess, match, sigma, 0.0) is False


def test_a_correction_within_the_floor_never_strays() -> None:
    """Updated at every scan the motion model's deviations are millimetres."""
    prev, guess = np.zeros(3), np.array([0.02, 0.0, 0.0])
    sigma = np.array([0.002, 0.001, 0.001])
    inside, beyond = guess.copy(), guess.copy()
    inside[0] += STRAY_FLOOR_M - 0.01
    beyond[0] += STRAY_FLOOR_M + 0.01
    assert not strays(prev, guess, inside, sigma, 4.0)
    assert strays(prev, guess, beyond, sigma, 4.0)


async def test_the_plugin_counts_the_updates_whose_matches_strayed(
    robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    """The hall's two scans through the SLAM plugin, as the drivers publish them: the
    second update's matches stray, and the plugin counts (and logs) it."""
    data = np.load(FIXTURE)
    robot = robot_config(slam={"particles": 30, "maxUrange": 5.0, "maxRange": 12.0})
    ctx = make_ctx(robot, "slam")
    plugin = SlamPlugin(robot)
    statuses = ctx.bus.subscribe(SLAM_STATUS, mode="queue", maxsize=16)
    task = asyncio.create_task(plugin.run(ctx), name="slam-under-test")
    await asyncio.sleep(0)
    try:
        for k, stamp in enumerate(data["stamps"].tolist()):
            ranges = data[f"ranges{k}"]
            quality = np.full(ranges.shape, 47, np.uint8)
            # scan_time 0: the fixture is deskewed already
            scan = Scan(stamp, data[f"angles{k}"], ranges, ranges > 0.0, quality, 0.15, 12.0, 0.0)
            ctx.bus.publish(ODOM, Odometry(stamp, Pose2D(*data["odom"][k].tolist()), 0.0, 0.0))
            ctx.bus.publish(SCAN, scan)
            async with asyncio.timeout(120):  # the first scan compiles the kernels
                while (await statuses.get()).stamp != stamp:
                    pass
    finally:
        await cancel_and_wait(task)
    assert plugin.updates == 2
    assert plugin.strayed_updates == 1
