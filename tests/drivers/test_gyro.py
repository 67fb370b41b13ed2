"""The gyro's bias, learned while the wheels stand (robotd/drivers/kobuki/gyro.py), through
the odometry that uses it: packets as the base sends them, its angle in hundredths of a
degree and wrapped at ±180°, its encoders in ticks."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from robotd.config import RobotConfig
from robotd.drivers.kobuki.gyro import MAX_BIAS_RAD_S, SETTLE_S, GyroBias
from robotd.drivers.kobuki.motion import DiffDriveOdometry, Reading
from robotd.drivers.kobuki.plugin import STATE_NAME, KobukiPlugin, OdomSnapshot
from robotd.drivers.kobuki.protocol import (
    METRES_PER_TICK,
    WHEEL_BASE_M,
    CoreSensors,
    Inertia,
)
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import GYRO
from robotd.plugins import PluginContext
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import PtyPort
from robotd.sim.scripted import UnicycleBase
from robotd.sim.sources import BaseFeedback
from robotd.state import StateStore
from tests.drivers.support import WAIT_S, running

BIAS = math.radians(1.5) / 60.0
"""1.5°/min: within what a calibrated Kobuki leaves."""
PACKET_S = 0.02


class Base:
    """A base whose true heading the test sets; its gyro reads it plus a constant bias."""

    def __init__(self, bias: float = BIAS) -> None:
        self.bias = bias
        self.t = 0.0
        self.heading = 0.0
        self.gyro = 0.0
        self.left = self.right = 0.0  # wheel travel, m

    def step(self, v: float = 0.0, omega: float = 0.0, turned_by_hand: float = 0.0) -> None:
        """One packet: the wheels drive (v, ω); a turn by hand moves no wheel."""
        self.t += PACKET_S
        self.left += (v - omega * WHEEL_BASE_M / 2) * PACKET_S
        self.right += (v + omega * WHEEL_BASE_M / 2) * PACKET_S
        turn = omega * PACKET_S + turned_by_hand
        self.heading += turn
        self.gyro += turn + self.bias * PACKET_S

    def packet(self) -> tuple[CoreSensors, Inertia]:
        ticks = [round(w / METRES_PER_TICK) & 0xFFFF for w in (self.left, self.right)]
        core = CoreSensors(round(self.t * 1000) & 0xFFFF, 0, 0, 0, *ticks)
        return core, Inertia(round(math.degrees(wrap_angle(self.gyro)) * 100), 0)


def run(odo: DiffDriveOdometry, base: Base, seconds: float, **motion: float) -> None:
    for _ in range(round(seconds / PACKET_S)):
        base.step(**motion)
        odo.update(*base.packet())


def heading_error(odo: DiffDriveOdometry, base: Base) -> float:
    return abs(wrap_angle(odo.theta - base.heading))


def test_standing_it_learns_the_bias_and_holds_the_heading_then_drives_without_it() -> None:
    odo, base = DiffDriveOdometry(gyro_bias=GyroBias(calibration_s=10.0)), Base()
    odo.update(*base.packet())
    run(odo, base, 10.0)
    assert not odo.gyro_bias.calibrated
    run(odo, base, 2.0)  # 10 s measured after the settling, in whole blocks
    assert odo.gyro_bias.calibrated
    # 12 s standing: the gyro drifted 0.3°; the heading only while it settled.
    assert heading_error(odo, base) <= BIAS * (SETTLE_S + PACKET_S) + 1e-9
    assert odo.gyro_bias.rate == pytest.approx(BIAS, rel=0.05)
    # A minute round a 1.5 m circle: the raw gyro would be 1.5° off, this within 0.1°.
    before = heading_error(odo, base)
    run(odo, base, 60.0, v=0.15, omega=0.1)
    assert heading_error(odo, base) - before < math.radians(0.1)
    assert math.degrees(BIAS * 60.0) == pytest.approx(1.5)


def test_without_a_stand_the_gyro_is_taken_as_it_reads() -> None:
    odo, base = DiffDriveOdometry(), Base()
    odo.update(*base.packet())
    run(odo, base, 30.0, v=0.15, omega=0.1)
    assert odo.gyro_bias.rate == 0.0
    assert not odo.gyro_bias.calibrated
    assert wrap_angle(odo.theta - base.heading) == pytest.approx(BIAS * 30.0, abs=2e-4)


def test_a_robot_turned_by_hand_while_its_wheels_stand_keeps_that_turn_and_its_bias() -> None:
    odo, base = DiffDriveOdometry(), Base()
    odo.update(*base.packet())
    run(odo, base, 12.0)
    learned = odo.gyro_bias.rate
    run(odo, base, 2.0, turned_by_hand=math.radians(90.0) / 100)  # 90° in 2 s, wheels still
    run(odo, base, 3.0)
    assert heading_error(odo, base) < math.radians(0.1)
    assert odo.gyro_bias.rate == pytest.approx(learned, rel=0.05)
    # The next stand measures again.
    run(odo, base, 1.0, v=0.2)
    run(odo, base, 5.0)
    assert odo.gyro_bias.rate == pytest.approx(BIAS, rel=0.05)


def test_a_large_bias_is_still_a_bias_and_a_fast_slow_turn_is_not() -> None:
    large = 0.8 * MAX_BIAS_RAD_S
    odo, base = DiffDriveOdometry(), Base(bias=large)
    odo.update(*base.packet())
    run(odo, base, 12.0)
    assert odo.gyro_bias.rate == pytest.approx(large, rel=0.02)
    assert heading_error(odo, base) < large * (SETTLE_S + PACKET_S) + 1e-3
    # Standing while turned at twice the largest bias, slowly: a turn, taken up whole.
    odo, base = DiffDriveOdometry(), Base(bias=0.0)
    odo.update(*base.packet())
    run(odo, base, 20.0, turned_by_hand=2 * MAX_BIAS_RAD_S * PACKET_S)
    assert heading_error(odo, base) < math.radians(1.5)
    assert odo.gyro_bias.rate == 0.0


def test_the_heading_through_the_gyros_wrap_at_180_degrees() -> None:
    odo, base = DiffDriveOdometry(), Base(bias=0.0)
    base.gyro = math.radians(170.0)  # the odom frame's heading starts at 0 all the same
    odo.update(*base.packet())
    run(odo, base, 3.0, v=0.1, omega=0.2)  # 34°, the gyro through +180°
    assert heading_error(odo, base) < math.radians(0.05)


def test_a_restored_estimate_counts_as_calibrated() -> None:
    bias = GyroBias(calibration_s=10.0)
    bias.restore(BIAS, 9.5, 10.0)  # measured 10 s, which count 9.5 s by now
    assert bias.calibrated
    assert bias.rate == pytest.approx(BIAS)
    assert (bias.weight_s, bias.learned_s) == (9.5, 10.0)
    short = GyroBias(calibration_s=10.0)
    short.restore(BIAS, 3.0, 3.0)
    assert not short.calibrated
    assert GyroBias(calibration_s=0.0).calibrated


# -- the driver on the bus, against the emulated base -------------------------------------


class DriftingBase(UnicycleBase):
    """An ideal base whose gyro drifts by ``bias`` (rad/s) from its first packet."""

    def __init__(self, bias: float) -> None:
        super().__init__()
        self.bias = bias
        self._t0: float | None = None

    def feedback(self, t: float) -> BaseFeedback:
        if self._t0 is None:
            self._t0 = t
        fb = super().feedback(t)
        drift = self.bias * (t - self._t0)
        return replace(fb, heading_rad=fb.heading_rad + drift, rate_rad_s=fb.rate_rad_s + self.bias)


async def test_the_standing_base_reports_its_gyro_calibrated_and_a_restart_keeps_the_bias(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    port = PtyPort(tmp_path / "kobuki")
    drift = math.radians(10.0) / 60.0  # 10°/min: 17 of the gyro's 0.01° steps a second
    emu = KobukiEmulator(DriftingBase(bias=drift))
    robot = robot_config(devices={"base": {"port": port.path, "gyro_calibration_s": 2.0}})
    ctx = make_ctx(robot)
    gyro = ctx.bus.subscribe(GYRO, maxsize=1024)
    async with running(emu.serve(port)):  # the base stays powered throughout
        async with running(KobukiPlugin(robot).run(ctx)):
            async with asyncio.timeout(WAIT_S):
                first = await gyro.get()
                while not (status := await gyro.get()).calibrated:
                    pass
            await asyncio.sleep(2 * KobukiPlugin.SAVE_EVERY_S)
        saved = OdomSnapshot.from_json(StateStore(robot.state_dir / "state").load_json(STATE_NAME))
        # The daemon restarts on the same base: calibrated from its first report.
        ctx = make_ctx(robot, "restarted")
        gyro = ctx.bus.subscribe(GYRO, maxsize=1024)
        async with running(KobukiPlugin(robot).run(ctx)):
            async with asyncio.timeout(WAIT_S):
                again = await gyro.get()
    assert not first.calibrated
    assert status.bias_rad_s == pytest.approx(drift, rel=0.1)
    assert status.learned_s >= 2.0
    assert saved.gyro_bias[0] == pytest.approx(status.bias_rad_s, rel=0.1)
    assert again.calibrated
    port.close()


def test_a_saved_bias_no_gyro_has_is_refused_and_an_old_file_has_none() -> None:
    bias = (BIAS, 11.5, 12.0)
    saved = OdomSnapshot("boot", 1.0, Reading(0, 0, 0), Pose2D(0.0, 0.0, 0.0), 0.0, 7, bias)
    assert OdomSnapshot.from_json(saved.to_json()) == saved
    old = saved.to_json()
    del old["gyro_bias"]
    assert OdomSnapshot.from_json(old).gyro_bias == (0.0, 0.0, 0.0)
    for bad in ([1.0, 12.0, 12.0], [BIAS, -1.0, 1.0], [BIAS, 1.0, -1.0], [BIAS, 12.0], "fast"):
        with pytest.raises(ValueError, match="gyro_bias"):
            OdomSnapshot.from_json({**saved.to_json(), "gyro_bias": bad})
