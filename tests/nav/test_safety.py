"""Bumper safety and the velocity mux: pure state machines, then the plugin on a real bus."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
import pytest

from robotd.aio import cancel_and_wait
from robotd.bus import Subscription
from robotd.frames import Pose2D
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    CMD_VEL,
    ODOM,
    SAFETY,
    SCAN,
    Bumper,
    BumperBits,
    CliffBits,
    Odometry,
    SafetyEvent,
    Scan,
    VelocityCommand,
    VelocitySource,
    WheelDropBits,
)
from robotd.nav.config import SafetyConfig
from robotd.nav.safety.core import Hazard, Mux, SafetyLatch
from robotd.nav.safety.plugin import SafetyPlugin
from robotd.plugins import PluginContext

S = VelocitySource
WAIT_S = 3.0


def cmd(v: float, source: VelocitySource, stamp: float = 0.0) -> VelocityCommand:
    return VelocityCommand(stamp, v, 0.0, source)


def test_mux_priority_and_timeouts() -> None:
    mux = Mux({S.SAFETY: 0.5, S.TELEOP: 0.5, S.CONTROLLER: 0.3})
    assert mux.winner(0.0) is None
    ctrl = cmd(0.2, S.CONTROLLER)
    mux.offer(ctrl, 0.0)
    assert mux.winner(0.1) is ctrl
    tele = cmd(-0.1, S.TELEOP)
    mux.offer(tele, 0.1)
    assert mux.winner(0.2) is tele  # teleop beats the controller
    mux.offer(cmd(0.3, S.CONTROLLER), 0.2)
    assert mux.winner(0.25) is tele
    safe = cmd(0.0, S.SAFETY)
    mux.offer(safe, 0.3)
    assert mux.winner(0.35) is safe
    assert mux.winner(0.79) is safe
    assert mux.winner(0.81) is None  # every source silent: the caller stops the base
    mux.offer(ctrl, 1.0)
    mux.clear()
    assert mux.winner(1.0) is None


def test_mux_refuses_non_finite_commands() -> None:
    mux = Mux({S.CONTROLLER: 1.0})
    mux.offer(VelocityCommand(0.0, float("nan"), 0.0), 0.0)
    mux.offer(VelocityCommand(0.0, 0.1, float("inf")), 0.0)
    assert mux.winner(0.0) is None


def press(t: float, bits: BumperBits = BumperBits.CENTRE) -> Bumper:
    return Bumper(t, bumper=bits)


def test_latch_press_stops_backs_off_by_odometry_then_stops() -> None:
    cfg = SafetyConfig(backoff_distance=0.1, backoff_speed=0.1)
    latch = SafetyLatch(cfg)
    assert latch.command(0.0, None) == (None, [])
    events = latch.on_bumper(press(1.0), 1.0, Pose2D(2.0, 0.0, 0.0))
    assert [e.kind for e in events] == ["bumper"]
    assert events[0].active
    first, _ = latch.command(1.0, Pose2D(2.0, 0.0, 0.0))
    assert first is not None
    assert (first.v, first.omega, first.source) == (0.0, 0.0, S.SAFETY)
    reverse, _ = latch.command(1.05, Pose2D(2.0, 0.0, 0.0))
    assert reverse is not None
    assert reverse.v == pytest.approx(-0.1)
    latch.on_bumper(Bumper(1.1), 1.1, Pose2D(1.98, 0.0, 0.0))  # released while reversing
    still, _ = latch.command(1.5, Pose2D(1.95, 0.0, 0.0))
    assert still is not None
    assert still.v < 0.0
    done, events = latch.command(2.0, Pose2D(1.899, 0.0, 0.0))
    assert done is not None
    assert done.v == 0.0
    assert [(e.kind, e.active) for e in events] == [("bumper", False)]
    assert latch.state is Hazard.CLEAR
    assert latch.command(2.1, None) == (None, [])


def test_latch_without_odometry_backs_off_for_distance_over_speed_and_holds_if_pressed() -> None:
    latch = SafetyLatch(SafetyConfig(backoff_distance=0.05, backoff_speed=0.1))
    latch.on_bumper(press(0.0, BumperBits.LEFT), 0.0, None)
    assert latch.command(0.0, None)[0] == VelocityCommand.stop(0.0)
    reverse = latch.command(0.3, None)[0]
    assert reverse is not None
    assert reverse.v < 0.0
    latch.on_bumper(press(0.4, BumperBits.LEFT), 0.4, None)  # still pressed
    done, events = latch.command(0.55, None)
    assert done is not None
    assert done.v == 0.0
    assert events[0].active  # still pressed: holding
    assert latch.state is Hazard.HOLD
    assert latch.command(0.6, None)[0] == VelocityCommand.stop(0.6)
    events = latch.on_bumper(Bumper(0.7), 0.7, None)
    assert [(e.kind, e.active) for e in events] == [("bumper", False)]
    assert latch.state is Hazard.CLEAR


def test_latch_cliff_and_wheel_drop_stop_while_they_last() -> None:
    latch = SafetyLatch(SafetyConfig())
    events = latch.on_bumper(Bumper(0.0, cliff=CliffBits.RIGHT), 0.0, None)
    assert [e.kind for e in events] == ["cliff"]
    assert latch.command(0.1, None)[0] == VelocityCommand.stop(0.1)
    assert latch.on_bumper(Bumper(0.2, wheel_drop=WheelDropBits.LEFT), 0.2, None) == []
    assert latch.command(0.3, None)[0] == VelocityCommand.stop(0.3)
    events = latch.on_bumper(Bumper(0.4), 0.4, None)
    assert [(e.kind, e.active) for e in events] == [("floor", False)]
    assert latch.command(0.5, None) == (None, [])


# -- the plugin on the bus ---------------------------------------------------------------


@contextlib.asynccontextmanager
async def running(plugin: SafetyPlugin, ctx: PluginContext) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(plugin.run(ctx), name="test.safety")
    await asyncio.sleep(0)  # let it subscribe
    try:
        yield task
    finally:
        await cancel_and_wait(task)


async def until(sub: Subscription[Any], pred: Callable[[Any], bool]) -> list[Any]:
    """Messages up to and including the first that satisfies ``pred``."""
    seen = []
    async with asyncio.timeout(WAIT_S):
        while True:
            msg = await sub.get()
            seen.append(msg)
            if pred(msg):
                return seen


def drain(sub: Subscription[Any]) -> list[Any]:
    out = []
    while (msg := sub.get_nowait()) is not None:
        out.append(msg)
    return out


@pytest.fixture
def safety_robot(robot_config: Callable[..., Any]) -> Any:
    return robot_config(
        nav={
            "safety": {
                "backoff_distance": 0.05,
                "backoff_speed": 0.1,
                "controller_timeout_s": 0.3,
                "teleop_timeout_s": 0.3,
                "mux_rate_hz": 50.0,
            }
        }
    )


async def test_controller_passes_through_and_silence_stops(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
        await until(base, lambda c: c.v == pytest.approx(0.2))
        # No more controller commands: the mux stops the base once they time out.
        seen = await until(base, lambda c: c.v == 0.0)
        assert all(c.v == pytest.approx(0.2) for c in seen[:-1])


async def test_teleop_overrides_controller_until_it_times_out(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(CMD_VEL, cmd(-0.1, S.TELEOP))
        await until(base, lambda c: c.source is S.TELEOP)
        drain(base)
        ctx.bus.publish(CMD_VEL, cmd(0.3, S.CONTROLLER))  # loses while teleop is fresh
        seen = await until(base, lambda c: True)
        assert seen[-1].source is S.TELEOP
        for _ in range(40):  # the controller keeps talking; teleop falls silent
            ctx.bus.publish(CMD_VEL, cmd(0.3, S.CONTROLLER))
            seen = await until(base, lambda c: True)
            if seen[-1].source is S.CONTROLLER:
                break
        assert seen[-1].v == pytest.approx(0.3)


async def test_bumper_press_overrides_at_once_backs_off_and_reports(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    events = ctx.bus.subscribe(SAFETY, "queue")
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(ODOM, Odometry(time.monotonic(), Pose2D(0.0, 0.0, 0.0), 0.2, 0.0))
        ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
        await until(base, lambda c: c.v > 0.0)
        ctx.bus.publish(BUMPER, press(0.0))
        # The bumper handler publishes the stop itself, before anything else runs.
        seen = await until(base, lambda c: c.source is S.SAFETY)
        assert seen[-1].v == 0.0
        assert len(seen) <= 2  # at most one mux tick raced it
        event = await events.get()
        assert (event.kind, event.active) == ("bumper", True)
        # The controller keeps pushing forward: ignored; the base reverses.
        ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
        reverse = await until(base, lambda c: c.v < 0.0)
        assert all(c.source is S.SAFETY for c in reverse)
        ctx.bus.publish(BUMPER, Bumper(0.1))  # released
        ctx.bus.publish(ODOM, Odometry(time.monotonic(), Pose2D(-0.06, 0.0, 0.0), -0.1, 0.0))
        end: SafetyEvent = await asyncio.wait_for(events.get(), 3.0)
        assert (end.kind, end.active) == ("bumper", False)
        # The forward command from before the press may not come back: stop.
        after = await until(base, lambda c: c.source is not S.SAFETY)
        assert after[-1].v == 0.0


async def test_cliff_stops_the_base_while_it_lasts(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(BUMPER, Bumper(0.0, cliff=CliffBits.CENTRE))
        await until(base, lambda c: c.source is S.SAFETY and c.v == 0.0)
        for _ in range(5):
            ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
            seen = await until(base, lambda c: True)
            assert seen[-1].v == 0.0
        ctx.bus.publish(BUMPER, Bumper(0.1))
        ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
        await until(base, lambda c: c.v == pytest.approx(0.2))


async def test_shutdown_publishes_a_stop(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(CMD_VEL, cmd(0.2, S.CONTROLLER))
        await until(base, lambda c: c.v > 0.0)
    # Cancelled: its last word is a stop.
    last = drain(base)[-1]
    assert (last.v, last.omega) == (0.0, 0.0)


def test_a_back_off_measures_only_on_fresh_odometry(safety_robot: Any) -> None:
    """Odometry that stopped coming (the base link is down) would never show the distance:
    the back-off then reverses for its nominal time, not three times it."""
    plugin = SafetyPlugin(safety_robot)
    now = time.monotonic()
    plugin._odom = Odometry(now - 0.1, Pose2D(1.0, 0.0, 0.0), 0.0, 0.0)
    assert plugin._fresh_odom(now) == Pose2D(1.0, 0.0, 0.0)
    plugin._odom = Odometry(now - safety_robot.nav.safety.odom_timeout_s - 0.1, Pose2D(), 0.0, 0.0)
    assert plugin._fresh_odom(now) is None


def test_teleop_falls_silent_half_a_second_after_its_last_command() -> None:
    """The deadman of the operator's Teleop panel: the mux keeps a teleop command for
    ``teleop_timeout_s`` (0.5 s by default), then lets the next source (or a stop) win."""
    mux = Mux.from_config(SafetyConfig())
    tele = cmd(0.15, S.TELEOP)
    mux.offer(tele, 10.0)
    assert mux.winner(10.0 + 0.49) is tele
    assert mux.winner(10.0 + 0.51) is None


def scan_with_wall(distance: float | None, stamp: float) -> Scan:
    """A revolution with a wall ``distance`` ahead over ±20° (None: nothing near)."""
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    ranges = np.full(360, 4.0)
    if distance is not None:
        ranges[np.abs(angles) < math.radians(20)] = distance
    return Scan(stamp, angles, ranges, np.ones(360, bool), np.full(360, 40, np.uint8),
                0.15, 12.0, 0.2)  # fmt: skip


async def test_the_obstacle_guards_hold_teleop_but_let_it_turn(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    events = ctx.bus.subscribe(SAFETY, "queue")
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(SCAN, scan_with_wall(0.3, time.monotonic()))
        ctx.bus.publish(CMD_VEL, VelocityCommand(0.0, 0.15, 0.4, S.TELEOP))
        held = await until(base, lambda c: c.source is S.TELEOP)
        assert held[-1].v == 0.0
        assert held[-1].omega == pytest.approx(0.4)
        event = await events.get()
        assert (event.kind, event.active) == ("guard", True)
        assert "lidar" in event.detail
        ctx.bus.publish(CMD_VEL, VelocityCommand(0.0, -0.1, 0.0, S.TELEOP))  # backing away
        away = await until(base, lambda c: c.source is S.TELEOP and c.v != 0.0)
        assert away[-1].v == pytest.approx(-0.1)
        assert not (await events.get()).active
        ctx.bus.publish(SCAN, scan_with_wall(None, time.monotonic()))
        ctx.bus.publish(CMD_VEL, VelocityCommand(0.0, 0.15, 0.0, S.TELEOP))
        free = await until(base, lambda c: c.source is S.TELEOP and c.v > 0.0)
        assert free[-1].v == pytest.approx(0.15)


async def test_teleop_without_a_recent_scan_does_not_drive_blind(
    safety_robot: Any, make_ctx: Callable[..., PluginContext]
) -> None:
    ctx = make_ctx(safety_robot, "safety")
    base = ctx.bus.subscribe(BASE_CMD, "queue", maxsize=1000)
    async with running(SafetyPlugin(safety_robot), ctx):
        ctx.bus.publish(CMD_VEL, VelocityCommand(0.0, 0.15, 0.0, S.TELEOP))
        seen = await until(base, lambda c: c.source is S.TELEOP)
        assert seen[-1].v == 0.0
