"""Bumper override end to end: emulated Kobuki on a pty -> driver -> safety -> driver -> pty.

Needs the drivers branch (the Kobuki emulator, pty ports and driver plugin); skipped until
it is merged. Latency figures come from ``bench/nav.py --base emulated``; here only the
behaviour: after the press the base receives a stop, then a reverse, then a stop, and
nothing forward in between.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from robotd.aio import cancel_and_wait
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import CMD_VEL, SAFETY, BumperBits, VelocityCommand
from robotd.nav.safety.plugin import SafetyPlugin
from robotd.plugins import PluginContext
from robotd.sim.unicycle import Unicycle, UnicycleNoise

kobuki_emu = pytest.importorskip("robotd.sim.kobuki_emu", reason="needs the drivers branch")
pty = pytest.importorskip("robotd.sim.pty", reason="needs the drivers branch")
kobuki = pytest.importorskip("robotd.drivers.kobuki.plugin", reason="needs the drivers branch")

WAIT_S = 10.0


class WireLog:
    """The world behind the emulator, logging every wheel-speed command off the wire."""

    def __init__(self, world: Unicycle) -> None:
        self.world = world
        self.commands: list[tuple[float, float, float]] = []

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self.commands.append((t, left_mm_s, right_mm_s))
        self.world.command(t, left_mm_s, right_mm_s)

    def feedback(self, t: float) -> object:
        return self.world.feedback(t)


async def next_packet(emu: object) -> None:
    n = emu.packets_sent  # type: ignore[attr-defined]
    await emu.changes.wait_until(lambda: emu.packets_sent > n)  # type: ignore[attr-defined]


async def test_bumper_press_stops_reverses_and_stops_the_emulated_base(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    port = pty.PtyPort(tmp_path / "kobuki")
    robot = robot_config(
        devices={"base": {"port": port.path}},
        nav={"safety": {"backoff_distance": 0.03, "backoff_speed": 0.1}},
    )
    world = Unicycle(Pose2D(), UnicycleNoise.none(), t=time.monotonic())  # the emulator's clock
    wire = WireLog(world)
    emu = kobuki_emu.KobukiEmulator(wire)
    ctx = make_ctx(robot, "safety")
    events = ctx.bus.subscribe(SAFETY, "queue")
    tasks = [
        asyncio.create_task(emu.serve(port), name="test.emu"),
        asyncio.create_task(kobuki.KobukiPlugin(robot).run(make_ctx(robot, "kobuki")), name="k"),
        asyncio.create_task(SafetyPlugin(robot).run(ctx), name="test.safety"),
    ]
    try:
        async with asyncio.timeout(WAIT_S):
            while not (wire.commands and wire.commands[-1][1] >= 100.0):  # ramped up
                ctx.bus.publish(CMD_VEL, VelocityCommand(time.monotonic(), 0.1, 0.0))
                await emu.changes.wait_until(lambda: bool(wire.commands))
                await next_packet(emu)
            pressed_at = len(wire.commands)
            world.bumper = int(BumperBits.CENTRE)

            def after() -> list[tuple[float, float]]:
                return [c[1:] for c in wire.commands[pressed_at:]]

            # The controller keeps pushing forward until the base reverses: it must not win.
            while not any(left < 0.0 for left, _ in after()):
                ctx.bus.publish(CMD_VEL, VelocityCommand(time.monotonic(), 0.1, 0.0))
                await next_packet(emu)
                if (0.0, 0.0) in after():
                    world.bumper = 0  # released once stopped
            world.bumper = 0  # backing away frees it (stop and reverse may share one packet wait)
            while (ev := await events.get()).active:
                pass
            # The controller fell silent: what follows the back-off is a stop.
            await emu.changes.wait_until(lambda: after()[-1] == (0.0, 0.0))
    finally:
        await cancel_and_wait(*reversed(tasks))
        port.close()
    sent = after()
    first_stop = sent.index((0.0, 0.0))
    # Before the stop only the forward command already on its way; after it, never forward.
    assert all(lr == sent[0] for lr in sent[:first_stop])
    rest = sent[first_stop:]
    assert all(left <= 0.0 and right <= 0.0 for left, right in rest)
    reverse = [lr for lr in rest if lr[0] < 0.0]
    assert reverse
    assert reverse[0][0] == pytest.approx(-100.0)
    assert (ev.kind, ev.active) == ("bumper", False)
