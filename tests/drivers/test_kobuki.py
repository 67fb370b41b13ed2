"""Kobuki codec (protocols.md §2 vectors, property tests), odometry, and the driver against
the emulator over real ptys: odometry, bumpers, deadman, limits, link loss, corruption, the
acceleration limiter, firmware refusal, the odom frame across a replug, a frozen daemon and a
restart (the daemon in a subprocess), and ``robotd base stop`` through the real CLI."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st
from structlog.testing import capture_logs

from robotd.config import RobotConfig
from robotd.drivers.kobuki.motion import (
    AccelerationLimiter,
    BaseClock,
    DiffDriveOdometry,
    Reading,
    continuity_break,
)
from robotd.drivers.kobuki.plugin import STATE_NAME, KobukiPlugin, OdomSnapshot
from robotd.drivers.kobuki.protocol import (
    STOP_FRAME,
    TICK_TO_RAD,
    BaseControl,
    CoreSensors,
    FeedbackPacket,
    Inertia,
    OtherCommand,
    PacketFinder,
    RequestExtra,
    Sound,
    SoundSequence,
    Version,
    base_control_to_wheels,
    decode_commands,
    decode_feedback,
    encode_base_control,
    encode_packet,
    encode_request_extra,
    encode_sound_sequence,
    split_sub_payloads,
    velocity_to_base_control,
)
from robotd.frames import wrap_angle
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    DEVICE,
    ODOM,
    BumperBits,
    CliffBits,
    Odometry,
    VelocityCommand,
)
from robotd.plugins import PluginContext
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import LineNoise, PtyPort
from robotd.sim.scripted import UnicycleBase
from robotd.state import StateStore
from tests.drivers.support import ROOT, WAIT_S, DaemonProcess, device_event, running

FEEDBACK = bytes.fromhex(
    "AA 55 1A 01 0F D2 04 02 00 00 FA FF 0A 00 00 00 00 00 A2 00 04 07 D8 DC 96 00 00 00 00 FC"
)

# ------------------------------------------------------------------ vectors (§2.2-2.6)


@pytest.mark.parametrize(
    ("frame", "wire"),
    [
        (encode_sound_sequence(Sound.ON), "AA 55 03 04 01 00 06"),
        (encode_base_control(100, 0), "AA 55 06 01 04 64 00 00 00 67"),
        (encode_base_control(115, 1), "AA 55 06 01 04 73 00 01 00 71"),
        (encode_base_control(-50, -300), "AA 55 06 01 04 CE FF D4 FE 18"),
        (STOP_FRAME, "AA 55 06 01 04 00 00 00 00 03"),
        (encode_request_extra(0x0B), "AA 55 04 09 02 0B 00 04"),
    ],
)
def test_command_vectors(frame: bytes, wire: str) -> None:
    assert frame == bytes.fromhex(wire)


def test_commands_decode() -> None:
    finder = PacketFinder()
    wire = encode_sound_sequence(0) + encode_base_control(-50, -300) + encode_request_extra(0x0B)
    wire += encode_packet(bytes((0x0C, 2, 0xF0, 0x00)))
    cmds = [c for p in finder.feed(wire) for c in decode_commands(p)]
    assert cmds == [
        SoundSequence(0),
        BaseControl(-50, -300),
        RequestExtra(0x0B),
        OtherCommand(0x0C, b"\xf0\x00"),
    ]


def test_feedback_vector() -> None:
    payloads = PacketFinder().feed(FEEDBACK)
    fb = decode_feedback(payloads[0])
    assert fb.core is not None
    assert fb.inertia is not None
    assert fb.core.timestamp_ms == 1234
    assert fb.core.bumper == BumperBits.CENTRE
    assert (fb.core.left_encoder, fb.core.right_encoder) == (65530, 10)
    assert fb.core.battery_dv == 162
    assert fb.inertia.angle_cdeg == -9000
    assert fb.inertia.rate_cdeg_s == 150
    assert encode_packet(fb_payload(fb)) == FEEDBACK


def fb_payload(fb: FeedbackPacket) -> bytes:
    return FeedbackPacket(core=fb.core, inertia=fb.inertia).encode()


def test_sub_payload_walk_skips_unknown_and_malformed() -> None:
    core = CoreSensors(1, 0, 0, 0, 5, 6).encode()
    payload = (
        bytes((0x03, 3, 1, 2, 3))  # docking IR: not used, skipped by SUBLEN
        + bytes((0x42, 2, 9, 9))  # an ID nobody knows: skipped by SUBLEN
        + core
        + bytes((0x04, 3, 0, 0, 0))  # inertia with the wrong SUBLEN
        + bytes((0x0D, 8, 7, 3))
        + bytes(6)  # raw gyro: 3 values need SUBLEN 8: fine
        + bytes((0x0D, 6, 7, 3))
        + bytes(4)  # raw gyro whose SUBLEN disagrees with its count
        + Version(1, 2, 0).encode(0x0B)
        + bytes((0x0A, 2, 104, 0))  # old-firmware 2-byte hardware version: code 104
        + bytes((0x13, 12))  # UDID running past the end
    )
    fb = decode_feedback(payload)
    assert fb.core == CoreSensors(1, 0, 0, 0, 5, 6)
    assert fb.inertia is None
    assert fb.firmware == Version(1, 2, 0)
    assert fb.hardware == Version(1, 0, 4)
    assert fb.udid is None
    assert fb.malformed == 3


@pytest.mark.parametrize(
    ("code", "version"),
    [
        (123, Version(1, 0, 0)),
        (110, Version(1, 1, 0)),
        (10101, Version(1, 1, 1)),
        (7, Version(0, 0, 0)),
    ],
)
def test_two_byte_firmware_versions_map_like_kobuki_core(code: int, version: Version) -> None:
    fb = decode_feedback(
        CoreSensors(0, 0, 0, 0, 0, 0).encode() + bytes((0x0B, 2)) + code.to_bytes(2, "little")
    )
    assert fb.firmware == version  # an unknown code is 0.0.0: an incompatible major


def test_the_emulators_optional_sub_payloads_are_well_formed() -> None:
    emu = KobukiEmulator(UnicycleBase())
    payload = PacketFinder().feed(emu.packet(0.0))[0]
    pieces, leftover = split_sub_payloads(payload)
    assert [ident for ident, _ in pieces] == [0x01, 0x04, 0x03, 0x05, 0x06, 0x0D, 0x10]
    assert leftover == 0
    assert decode_feedback(payload).malformed == 0
    bare = KobukiEmulator(UnicycleBase(), optional=False)
    assert [i for i, _ in split_sub_payloads(PacketFinder().feed(bare.packet(0.0))[0])[0]] == [1, 4]


packets = st.lists(st.binary(min_size=3, max_size=255), min_size=1, max_size=12)


@given(packets, st.binary(max_size=80), st.data())
def test_packet_finder_round_trip_resync_and_chunking(
    payloads: list[bytes], garbage: bytes, data: st.DataObject
) -> None:
    wire = garbage + b"".join(encode_packet(p) for p in payloads)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=8)))
    finder = PacketFinder()
    got: list[bytes] = []
    prev = 0
    for cut in [*cuts, len(wire)]:
        got += finder.feed(wire[prev:cut])
        prev = cut
    # Garbage can fake a header that swallows the first packet(s); after that, exact.
    lost = len(payloads) - len(got)
    assert got == payloads[lost:]
    if b"\xaa" not in garbage:
        assert lost == 0
        assert finder.bytes_skipped == len(garbage)


@given(st.lists(st.binary(max_size=120), max_size=20), st.booleans())
def test_packet_finder_accounts_for_every_random_byte(chunks: list[bytes], rescan: bool) -> None:
    finder = PacketFinder(rescan=rescan)
    got = [p for c in chunks for p in finder.feed(c)]
    delivered = sum(len(p) + 4 for p in got)
    assert sum(map(len, chunks)) == delivered + finder.bytes_skipped + len(finder._buf)
    assert finder.packets == len(got)


clean_payloads = st.lists(
    st.lists(st.integers(0, 0xA9), min_size=3, max_size=255).map(bytes), min_size=1, max_size=12
)
SENTINELS = [bytes((0x20, 1, i)) for i in range(40)]  # 40 × 7 bytes > the longest LEN


@pytest.mark.parametrize("rescan", [True, False])
@given(payloads=clean_payloads, where=st.integers(0, 10_000), bit=st.integers(0, 7))
@example(payloads=[bytes(3), bytes(3), bytes(8)], where=1360, bit=5)  # CI found it
def test_a_damaged_packet_costs_only_itself_or_what_its_len_covers(
    rescan: bool, payloads: list[bytes], where: int, bit: int
) -> None:
    frames = [encode_packet(p) for p in payloads]
    i = where % len(frames)
    damaged = bytearray(frames[i])
    damaged[where % len(damaged)] ^= 1 << bit
    finder = PacketFinder(rescan=rescan)
    wire = b"".join([*frames[:i], bytes(damaged), *frames[i + 1 :], *map(encode_packet, SENTINELS)])
    got = finder.feed(wire)
    assert finder.bad_checksum + finder.bad_length + finder.bytes_skipped > 0
    # A damaged LEN whose span's XOR comes out right by chance (1 in 256: the protocol's
    # 8-bit checksum cannot tell) makes one wrong packet, which costs what that LEN covers.
    bogus = [p for p in got if p not in payloads and p not in SENTINELS]
    assert len(bogus) <= 1
    if rescan and not bogus:
        # Only the damaged packet is lost.
        assert got == payloads[:i] + payloads[i + 1 :] + SENTINELS
    else:
        # kobuki_core: also whatever the damaged LEN swallowed, never more than 256 bytes.
        assert got[:i] == payloads[:i]
        assert got[-20:] == SENTINELS[-20:]


# ------------------------------------------------------------------ (v, ω) <-> Base Control


def test_speed_radius_conversion_vectors() -> None:
    assert velocity_to_base_control(0.0, 1.0) == BaseControl(115, 1)
    assert velocity_to_base_control(0.1, 0.0) == BaseControl(100, 0)
    assert velocity_to_base_control(0.0, 0.0) == BaseControl(0, 0)
    # R = 1000·0.2/0.5 = 400 mm, outer wheel (R + 115)·0.5 = 257.5 -> 257 (truncated)
    assert velocity_to_base_control(0.2, 0.5) == BaseControl(257, 400)
    # Backwards, rotating counter-clockwise: R = −400 < 0 uses (R − b/2)·ω = −128.75.
    assert velocity_to_base_control(-0.1, 0.25) == BaseControl(-128, -400)
    assert velocity_to_base_control(100.0, 0.0) == BaseControl(32767, 0)


@given(st.floats(-0.7, 0.7), st.floats(-math.pi, math.pi))
def test_emulator_inverts_the_drivers_mapping(v: float, omega: float) -> None:
    # Radii beyond int16 saturate at 32.767 m in kobuki_core too; not invertible.
    assume(abs(omega) < 1e-4 or abs(1000.0 * v / omega) < 32767.0)
    cmd = velocity_to_base_control(v, omega)
    left, right = base_control_to_wheels(cmd)
    b = 230.0
    want_left, want_right = 1000.0 * v - omega * b / 2, 1000.0 * v + omega * b / 2
    if cmd.radius_mm == 1:  # tiny radius: kobuki_core spins in place, dropping v
        want_left, want_right = -omega * b / 2, omega * b / 2
    elif cmd.radius_mm == 0:  # |ω| < 1e-4: straight
        want_left = want_right = 1000.0 * v
    # speed and radius are truncated to whole mm: the error scales with the wheel speed
    # over the radius.
    tol = 1.5 + abs(want_right - want_left) / max(abs(cmd.radius_mm), 1) * 2
    assert left == pytest.approx(want_left, abs=tol)
    assert right == pytest.approx(want_right, abs=tol)


# ------------------------------------------------------------------ odometry


def test_odometry_handles_the_encoder_wrap() -> None:
    odo = DiffDriveOdometry(use_gyro_heading=False)
    assert not odo.update(CoreSensors(1000, 0, 0, 0, 65530, 65530), None)
    assert odo.update(CoreSensors(1020, 0, 0, 0, 4, 4), None)  # +10 ticks through the wrap
    assert odo.x == pytest.approx(10 * TICK_TO_RAD * 0.035)
    assert odo.y == 0.0
    assert odo.v == pytest.approx(10 * TICK_TO_RAD * 0.035 / 0.02)
    odo.update(CoreSensors(1040, 0, 0, 0, 65534, 65534), None)  # -6 ticks back
    assert odo.x == pytest.approx(4 * TICK_TO_RAD * 0.035)


def test_odometry_timestamp_wrap_and_encoder_heading() -> None:
    odo = DiffDriveOdometry(use_gyro_heading=False)
    odo.update(CoreSensors(65530, 0, 0, 0, 100, 100), None)
    odo.update(CoreSensors(14, 0, 0, 0, 90, 110), None)  # 20 ms later, spinning left
    d_theta = 0.035 * (20 * TICK_TO_RAD) / 0.230
    assert odo.theta == pytest.approx(d_theta)
    assert odo.omega == pytest.approx(d_theta / 0.020)
    assert odo.x == 0.0


def test_odometry_uses_the_gyro_heading_zeroed_at_first_reading() -> None:
    odo = DiffDriveOdometry()
    odo.update(CoreSensors(0, 0, 0, 0, 0, 0), Inertia(-9000, 0))
    odo.update(CoreSensors(20, 0, 0, 0, 100, 100), Inertia(-8000, 5000))
    assert odo.theta == pytest.approx(math.radians(10.0))
    assert odo.omega == pytest.approx(math.radians(50.0))
    # The Euler step used the heading before it (0), so the move is along +x.
    assert odo.y == 0.0
    odo.restart(epoch=7)  # a power-cycled base: pose kept, new baselines, a new frame
    odo.update(CoreSensors(500, 0, 0, 0, 7, 7), Inertia(3000, 0))
    assert odo.theta == pytest.approx(math.radians(10.0))
    assert odo.epoch == 7


# ------------------------------------------------------------------ driver vs emulator


def _config(robot_config: Callable[..., RobotConfig], port: PtyPort, **base: Any) -> RobotConfig:
    # The limiter has its own test; the others see their commands applied as they are.
    section: dict[str, Any] = {
        "port": port.path,
        "reopen_after_s": 0.3,
        "reconnect_max_s": 0.2,
        "limit_acceleration": False,
    }
    section.update(base)
    return robot_config(devices={"base": section})


class Rig:
    """A Kobuki emulator on a pty and the driver plugin, on one bus."""

    def __init__(
        self,
        tmp_path: Path,
        robot_config: Callable[..., RobotConfig],
        make_ctx: Callable[..., PluginContext],
        **base: Any,
    ) -> None:
        self.port = PtyPort(tmp_path / "kobuki")
        self.base = UnicycleBase()
        self.emu = KobukiEmulator(self.base)
        self.robot = _config(robot_config, self.port, **base)
        self.ctx = make_ctx(self.robot)
        self.devices = self.ctx.bus.subscribe(DEVICE)
        self.plugin = KobukiPlugin(self.robot)

    def command(self, v: float, omega: float) -> None:
        self.ctx.bus.publish(BASE_CMD, VelocityCommand(time.monotonic(), v, omega))

    async def until(self, predicate: Callable[[], bool]) -> None:
        async with asyncio.timeout(WAIT_S):
            await self.emu.changes.wait_until(predicate)


async def test_odometry_follows_the_base(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    odom = rig.ctx.bus.subscribe(ODOM, mode="latest")
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        start = rig.emu.packets_sent
        while rig.emu.packets_sent < start + 40:  # 0.8 s of an arc, fresh commands
            rig.command(0.2, 0.5)
            sent = rig.emu.packets_sent
            await rig.until(lambda sent=sent: rig.emu.packets_sent > sent)  # type: ignore[misc]
        rig.command(0.0, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
        stopped = rig.emu.packets_sent
        await rig.until(lambda: rig.emu.packets_sent >= stopped + 3)
        async with asyncio.timeout(WAIT_S):
            while (o := await odom.get()).v != 0.0:
                pass
    truth = rig.base
    assert math.hypot(truth.x, truth.y) > 0.1
    # Euler steps per packet against the emulator's exact arcs: ~1 mm here, a few under load.
    assert o.pose.x == pytest.approx(truth.x, abs=0.005)
    assert o.pose.y == pytest.approx(truth.y, abs=0.005)
    assert o.pose.theta == pytest.approx(truth.heading, abs=0.002)
    assert rig.emu.base_control == BaseControl(0, 0)
    assert rig.plugin.firmware == Version(1, 2, 0)
    assert rig.plugin.hardware == Version(1, 0, 4)
    assert rig.plugin.udid == rig.emu.udid
    assert rig.plugin.stats.bad_checksum == 0
    rig.port.close()


async def test_bumper_on_every_packet_and_limits(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx, max_v=0.3)
    bumps = rig.ctx.bus.subscribe(BUMPER, maxsize=1024)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.command(5.0, 0.0)  # far beyond max_v
        await rig.until(lambda: rig.emu.base_control.speed_mm_s != 0)
        assert rig.emu.base_control == BaseControl(300, 0)
        rig.command(math.nan, 0.0)  # a hostile command stops the base
        await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
        rig.base.bumper = BumperBits.LEFT
        rig.base.cliff = CliffBits.RIGHT
        async with asyncio.timeout(WAIT_S):
            while not (b := await bumps.get()).pressed:
                pass
        assert b.bumper == BumperBits.LEFT
        assert b.cliff == CliffBits.RIGHT
        assert b.hazard
    # One Bumper per feedback packet decoded: a press is on the bus with the first packet
    # that carries it, not at some later change-detection tick.
    assert bumps.received == rig.plugin.stats.packets
    rig.port.close()


async def test_deadman_stops_the_base_without_fresh_commands(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx, deadman_s=0.2)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.command(0.1, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(100, 0))
        moving = rig.emu.base_controls
        await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
        # It kept re-sending the command after every packet until the deadman fired.
        assert rig.emu.base_controls > moving + 3
        assert rig.plugin.stats.deadman_stops == 1
    rig.port.close()


async def test_shutdown_and_emergency_stop_leave_the_base_stopped(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    serve = asyncio.create_task(rig.emu.serve(rig.port), name="emu")
    async with running(rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.command(0.2, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(200, 0))
        # Emergency stop while running: written straight to the open port.
        seen = len(rig.base.commands)
        rig.plugin.emergency_stop()
        await rig.until(lambda: (0.0, 0.0) in [c[1:] for c in rig.base.commands[seen:]])
        rig.command(0.2, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(200, 0))
    # Shutdown: the plugin's last word is a stop.
    await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
    # Emergency stop with the plugin gone: it opens the port itself.
    rig.emu.base_control = BaseControl(123, 0)
    await asyncio.to_thread(rig.plugin.emergency_stop)
    await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
    # And on a port that is not there at all, it returns quietly.
    rig.port.vanish()
    rig.plugin.emergency_stop()
    serve.cancel()
    await asyncio.gather(serve, return_exceptions=True)
    rig.port.close()


async def test_silent_base_is_not_alive_then_reopened(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.command(0.1, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(100, 0))
        rig.emu.freeze()
        ev = await device_event(rig.devices, "base", False)
        assert ev.detail == "no feedback"
        await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))  # one stop
        seen = len(rig.base.commands)
        # While not alive nothing else is sent, not even for a new command...
        rig.command(0.1, 0.0)
        connects = rig.plugin.stats.connects
        await rig.until(lambda: rig.plugin.stats.connects > connects)  # ... until reopened
        assert (100.0, 100.0) not in [c[1:] for c in rig.base.commands[seen:]]
        rig.emu.thaw()
        await device_event(rig.devices, "base", True)
    assert rig.plugin.stats.link_timeouts >= 1
    rig.port.close()


async def test_vanished_port_is_reopened(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    odom = rig.ctx.bus.subscribe(ODOM, mode="latest")
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.port.vanish()
        await device_event(rig.devices, "base", False)
        rig.port.reappear()
        await device_event(rig.devices, "base", True)
        async with asyncio.timeout(WAIT_S):
            await odom.get()
    assert rig.plugin.stats.connects == 2
    assert rig.plugin.stats.link_errors == 1
    rig.port.close()


async def test_line_noise_both_ways_costs_only_damaged_packets(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx, link_timeout_s=0.2)
    to_driver = LineNoise(seed=11, rate=0.1)
    to_base = LineNoise(seed=12, rate=0.1)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)) as tasks:
        await device_event(rig.devices, "base", True)
        await rig.until(lambda: rig.plugin.stats.packets >= 5)
        sent0, got0 = rig.emu.packets_sent, rig.plugin.stats.packets
        rig.port.corrupt_out, rig.port.corrupt_in = to_driver, to_base
        while rig.emu.packets_sent < sent0 + 150:  # 3 s of feedback
            rig.command(0.1, 0.2)
            n = rig.emu.packets_sent
            await rig.until(lambda n=n: rig.emu.packets_sent >= n + 5)  # type: ignore[misc]
        rig.port.corrupt_out = rig.port.corrupt_in = None
        sent1 = rig.emu.packets_sent
        await rig.until(lambda: rig.plugin.stats.packets >= got0 + (sent1 - sent0) - 60)
        got1 = rig.plugin.stats.packets
        assert not any(t.done() for t in tasks)
    stats = rig.plugin.stats
    lost = (sent1 - sent0) - (got1 - got0)
    assert to_driver.faults >= 5
    assert to_base.faults >= 5
    assert stats.bad_checksum + stats.bad_length + stats.bytes_skipped > 0
    assert 0 <= lost <= to_driver.faults + 2  # the damaged packets, and one in flight
    finder = rig.emu.finder
    assert finder.bad_checksum + finder.bad_length + finder.bytes_skipped > 0
    assert stats.connects == 1
    rig.port.close()


# ------------------------------------------------------------------ acceleration limiter


def test_limiter_ramps_like_kobuki_core_and_stops_at_once() -> None:
    lim = AccelerationLimiter()  # 0.5 / 0.6 m/s², 3.5 / 4.2 rad/s²
    lim.reset(0.0)
    vs = [lim.limit(0.3, 1.0, 0.02 * k)[0] for k in range(1, 40)]
    assert vs[0] == pytest.approx(0.01)  # 0.5 m/s² × 20 ms
    assert all(b - a <= 0.01 + 1e-12 for a, b in itertools.pairwise(vs))
    assert vs[-1] == pytest.approx(0.3)  # reached and held
    assert lim.omega == pytest.approx(1.0)
    # Braking uses the deceleration limit, and never passes through zero in one step.
    assert lim.limit(0.1, 1.0, 0.80)[0] == pytest.approx(0.3 - 0.012)
    assert lim.limit(-0.3, 1.0, 0.82)[0] == pytest.approx(0.3 - 0.024)
    # A full stop, and a command passed at once (the safety layer's), are not ramped.
    assert lim.limit(0.0, 0.0, 0.84) == (0.0, 0.0)
    assert lim.limit(-0.1, 0.0, 0.86, at_once=True) == (-0.1, 0.0)
    assert lim.limit(-0.3, 0.0, 0.88)[0] == pytest.approx(-0.11)  # reversing speeds up: accel
    # After a pause the step is capped (MAX_STEP_S), not accel × the whole pause.
    lim.reset(1.0)
    assert lim.limit(0.5, 0.0, 10.0)[0] == pytest.approx(0.5 * AccelerationLimiter.MAX_STEP_S)


async def test_driver_ramps_commands_but_sends_a_stop_at_once(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx, limit_acceleration=True)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        seen = len(rig.base.commands)
        while rig.emu.base_control != BaseControl(300, 0):  # a mux re-sending 0.3 m/s
            rig.command(0.3, 0.0)
            n = rig.emu.base_controls
            await rig.until(lambda n=n: rig.emu.base_controls > n)  # type: ignore[misc]
        ramp = [c[1] for c in rig.base.commands[seen:]]
        rig.command(0.0, 0.0)
        await rig.until(lambda: rig.emu.base_control == BaseControl(0, 0))
        sent = [c[1] for c in rig.base.commands[seen:]]
    # Up in steps of at most 0.5 m/s² × the limiter's longest step (0.1 s), over the 0.6 s
    # the ramp takes at 50 Hz, never down; ...
    steps = [b - a for a, b in itertools.pairwise(ramp)]
    assert all(0.0 <= d <= 500.0 * AccelerationLimiter.MAX_STEP_S + 1.0 for d in steps)
    assert sum(d > 0 for d in steps) >= 10
    # ... and from full speed to zero in one frame.
    first_stop = sent.index(0.0, len(ramp))
    assert sent[first_stop - 1] == pytest.approx(300.0)
    rig.port.close()


# ------------------------------------------------------------------ firmware


async def test_an_incompatible_firmware_is_refused_and_never_driven(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    rig.emu.firmware = Version(2, 0, 1)
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        ev = await device_event(rig.devices, "base", False)
        assert "firmware 2.0.1 is incompatible" in ev.detail
        start = rig.emu.base_controls
        while rig.emu.base_controls < start + 20:  # commands keep coming: none obeyed
            rig.command(0.2, 0.0)
            n = rig.emu.base_controls
            await rig.until(lambda n=n: rig.emu.base_controls > n)  # type: ignore[misc]
    assert rig.base.commands
    assert all(c[1:] == (0.0, 0.0) for c in rig.base.commands)
    assert rig.plugin.refused
    rig.port.close()


# ------------------------------------------------------------------ odom frame continuity


def test_continuity_break_rules() -> None:
    last = Reading(60000, 100, 200)
    # 2 s later, 1 m each wheel: continues.
    ok = Reading((60000 + 2000) & 0xFFFF, (100 + 11724) & 0xFFFF, (200 + 11724) & 0xFFFF)
    assert continuity_break(last, 10.0, ok, 12.0) is None
    # A power-cycled base: its clock restarted.
    why = continuity_break(last, 10.0, Reading(1500, 0, 0), 12.0)
    assert why is not None
    assert "clock" in why
    # The clock matches by chance, but the encoders jumped beyond top speed.
    jump = Reading((60000 + 2000) & 0xFFFF, 100 + 30000, 200)
    why = continuity_break(last, 10.0, jump, 12.0)
    assert why is not None
    assert "encoders" in why
    # Too old to tell a reboot from a whole clock wrap.
    why = continuity_break(last, 10.0, Reading((60000 + 3000) & 0xFFFF, 100, 200), 73.0)
    assert why is not None
    assert "old" in why


def test_base_clock_dates_a_backlog_by_the_packets_read_promptly() -> None:
    clock = BaseClock()
    for k in range(10):  # read on time: base time + a constant 5 ms of latency
        clock.observe((65000 + 20 * k) & 0xFFFF, 100.005 + 0.02 * k)
    # A backlog of 2 s read all at once, 3 s later: production times, not reading times.
    for k in range(10, 110):
        clock.observe((65000 + 20 * k) & 0xFFFF, 103.0)
    assert clock.produced_at == pytest.approx(100.005 + 0.02 * 109, abs=1e-3)


def test_odometry_integrates_a_long_step_as_an_arc() -> None:
    # 1 m of a quarter circle (radius 2/π m) in one 2 s step, as after a gap: the arc, not
    # an Euler step along the heading before it.
    odo = DiffDriveOdometry()
    odo.update(CoreSensors(0, 0, 0, 0, 0, 0), Inertia(0, 0))
    r, b = 2.0 / math.pi, 0.230
    ticks = [
        round(d / (0.035 * TICK_TO_RAD))
        for d in ((r - b / 2) * math.pi / 2, (r + b / 2) * math.pi / 2)
    ]
    odo.update(CoreSensors(2000, 0, 0, 0, ticks[0], ticks[1]), Inertia(9000, 0))
    assert (odo.x, odo.y) == (pytest.approx(r, abs=0.002), pytest.approx(r, abs=0.002))
    assert odo.theta == pytest.approx(math.pi / 2)


class PushedBase(UnicycleBase):
    """A base pushed along a circle at fixed wheel speeds whatever it is told (commands are
    recorded, not obeyed): it moves while the daemon is frozen, dead or not listening."""

    def __init__(self, left_m_s: float = 0.10, right_m_s: float = 0.14) -> None:
        super().__init__()
        self.left_m_s, self.right_m_s = left_m_s, right_m_s

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self._advance(t)
        self.commands.append((t, left_mm_s, right_mm_s))


async def _odom_near_truth(sub: Any, base: UnicycleBase, tol: float = 0.01) -> Odometry:
    """The next Odometry within ``tol`` of the base's true pose (it lags by a packet)."""
    async with asyncio.timeout(WAIT_S):
        while True:
            o = await sub.get()
            if math.hypot(o.pose.x - base.x, o.pose.y - base.y) < tol:
                return o


async def test_a_replugged_base_keeps_its_odom_frame(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    rig.base = rig.emu.source = PushedBase()
    odom = rig.ctx.bus.subscribe(ODOM, mode="latest")
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        before = await odom.get()
        rig.port.vanish()  # the base drives on, unobserved
        await device_event(rig.devices, "base", False)
        moved = rig.emu.packets_sent
        await asyncio.sleep(0.5)
        rig.port.reappear()
        await device_event(rig.devices, "base", True)
        after = await _odom_near_truth(odom, rig.base)
    assert rig.emu.packets_sent > moved  # the base kept talking (to nobody)
    assert rig.plugin.stats.connects == 2
    assert after.epoch == before.epoch  # the same odom frame, continued
    assert after.pose.theta == pytest.approx(rig.base.heading, abs=0.01)
    rig.port.close()


async def test_a_power_cycled_base_starts_a_new_odom_frame(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    odom = rig.ctx.bus.subscribe(ODOM, mode="latest")
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        before = await odom.get()
        rig.emu.power_cycle(1.0)
        await device_event(rig.devices, "base", False)
        await device_event(rig.devices, "base", True)
        async with asyncio.timeout(WAIT_S):
            while (after := await odom.get()).epoch == before.epoch:
                pass
    assert after.pose.x == pytest.approx(before.pose.x, abs=1e-6)  # starts where it was
    rig.port.close()


async def test_the_link_loop_beats_while_reading_and_while_the_port_is_missing(
    tmp_path: Path, robot_config: Callable[..., RobotConfig], make_ctx: Callable[..., PluginContext]
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx, reconnect_max_s=2.0)
    assert KobukiPlugin.heartbeat_s is not None
    async with running(rig.emu.serve(rig.port), rig.plugin.run(rig.ctx)):
        await device_event(rig.devices, "base", True)
        rig.port.vanish()
        await device_event(rig.devices, "base", False)
        beats = set()
        while len(beats) < 6:  # across the backoff's longer waits
            await asyncio.sleep(0.3)
            beats.add(rig.ctx.last_beat)
        assert rig.plugin.stats.connects == 1  # still missing, still beating
    rig.port.close()


# ------------------------------------------------------------------ the daemon as a process


class CirclingBase(PushedBase):
    """A :class:`PushedBase` whose true heading is known at any time (its start is the
    first time it is asked)."""

    @property
    def rate(self) -> float:
        return (self.right_m_s - self.left_m_s) / self.wheel_base_m

    def heading_at(self, t: float) -> float:
        assert self._t0 is not None
        return self.rate * (t - self._t0)

    _t0: float | None = None

    def feedback(self, t: float) -> Any:
        if self._t0 is None:
            self._t0 = t
        return super().feedback(t)


async def _snapshot(store: StateStore, newer_than: float = -math.inf) -> OdomSnapshot:
    """The saved odom frame, once one produced after ``newer_than`` is there."""
    async with asyncio.timeout(WAIT_S):
        while True:
            with contextlib.suppress(ValueError):  # StateError, or another run's leftovers
                value = store.load_json(STATE_NAME)
                if value is not None:
                    snap = OdomSnapshot.from_json(value)
                    if snap.produced_at > newer_than:
                        return snap
            await asyncio.sleep(0.05)


def _turned(a: OdomSnapshot, b: OdomSnapshot) -> float:
    return wrap_angle(b.pose.theta - a.pose.theta)


def _base_section(port: PtyPort) -> dict[str, Any]:
    return {"base": {"port": port.path, "link_timeout_s": 0.1, "reopen_after_s": 0.3}}


async def test_a_frozen_daemon_reads_the_backlog_and_keeps_its_link(tmp_path: Path) -> None:
    # SIGSTOP for longer than reopen_after_s: on SIGCONT the base's packets are waiting in
    # the buffer; the link was never lost and odometry counts the motion it missed.
    port = PtyPort(tmp_path / "kobuki")
    base = CirclingBase()
    emu = KobukiEmulator(base)
    daemon = DaemonProcess(tmp_path, ["kobuki"], _base_section(port))
    store = StateStore(tmp_path / "state" / "state")
    async with running(emu.serve(port)):
        await daemon.start()
        before = await _snapshot(store)
        daemon.send(signal.SIGSTOP)
        await asyncio.sleep(1.0)
        daemon.send(signal.SIGCONT)
        resumed = time.monotonic()
        after = await _snapshot(store, resumed)
        assert await daemon.stop() == 0
    assert daemon.logged("base link lost") == 0, "\n".join(daemon.lines)
    assert after.epoch == before.epoch
    truth = base.heading_at(after.produced_at) - base.heading_at(before.produced_at)
    assert _turned(before, after) == pytest.approx(truth, abs=0.02)
    port.close()


async def test_a_restarted_daemon_continues_the_odom_frame(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "kobuki")
    base = CirclingBase()
    emu = KobukiEmulator(base)
    store = StateStore(tmp_path / "state" / "state")
    async with running(emu.serve(port)):
        first = DaemonProcess(tmp_path, ["kobuki"], _base_section(port))
        await first.start()
        await _snapshot(store)
        killed = await _snapshot(store, time.monotonic())  # what SIGKILL leaves behind
        await first.stop(signal.SIGKILL)
        await asyncio.sleep(1.0)  # the base moves on meanwhile
        second = DaemonProcess(tmp_path, ["kobuki"], _base_section(port))
        await second.start()
        after = await _snapshot(store, time.monotonic())
        assert await second.stop() == 0
    assert second.logged("odometry continues") == 1
    assert after.epoch == killed.epoch
    truth = base.heading_at(after.produced_at) - base.heading_at(killed.produced_at)
    assert _turned(killed, after) == pytest.approx(truth, abs=0.02)
    port.close()


@pytest.mark.parametrize(
    ("spoil", "reason"),
    [
        (lambda v: {**v, "boot": "another"}, "another boot"),
        (lambda v: {**v, "produced_at": v["produced_at"] - 120.0}, "old"),
        (lambda v: {**v, "reading": "garbage"}, "unusable"),
        (None, "power-cycled"),
    ],
)
async def test_a_restart_after_a_change_starts_a_new_odom_frame(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
    spoil: Callable[[dict[str, Any]], dict[str, Any]] | None,
    reason: str,
) -> None:
    rig = Rig(tmp_path, robot_config, make_ctx)
    store = rig.ctx.store
    async with running(rig.emu.serve(rig.port)):
        async with running(rig.plugin.run(rig.ctx)):
            saved = await _snapshot(store, time.monotonic())
        value = store.load_json(STATE_NAME)
        assert value is not None
        if spoil is None:
            rig.emu.power_cycle(0.1)  # while no daemon listened
        else:
            store.save_json(STATE_NAME, spoil(value))
        plugin = KobukiPlugin(rig.robot)
        with capture_logs() as logs:
            ctx = make_ctx(rig.robot)  # its logger bound inside the capture
            async with running(plugin.run(ctx)):
                after = await _snapshot(store, time.monotonic())
    assert after.epoch != saved.epoch
    new = [e for e in logs if e["event"] == "odometry starts a new frame"]
    assert len(new) == 1
    assert reason in new[0]["reason"]
    rig.port.close()


# ------------------------------------------------------------------ robotd base stop


async def _base_stop(*args: str, env: dict[str, str] | None = None) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "robotd",
        "base",
        "stop",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
    )
    async with asyncio.timeout(WAIT_S):
        out, _ = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode()


async def test_base_stop_stops_a_base_without_the_daemon(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "kobuki")
    base = UnicycleBase()
    emu = KobukiEmulator(base)
    bare = tmp_path / "bare.yaml"
    bare.write_text("name: lyon\n")  # no port written: the daemon's loader decides
    written = tmp_path / "robot.yaml"
    written.write_text(f"name: lyon\ndevices:\n  base:\n    port: {port.path}\n")
    async with running(emu.serve(port)):
        for args, env in (
            (["--port", port.path], None),
            (["--config", str(written)], None),
            (["--config", str(bare)], {"ROBOTD_DEVICES__BASE__PORT": port.path}),
        ):
            emu.base_control, before = BaseControl(200, 0), emu.base_controls
            base.command(0.0, 200.0, 200.0)  # the firmware holds a drive command
            code, out = await _base_stop(*args, env=env)
            assert code == 0, out
            await emu.changes.wait_until(lambda b=before: emu.base_controls >= b + 5)  # type: ignore[misc]
            assert emu.base_control == BaseControl(0, 0)
            assert base.commands[-1][1:] == (0.0, 0.0)
            assert "stop frames sent" in out
    port.close()


async def test_base_stop_fails_clearly_without_a_port(tmp_path: Path) -> None:
    code, out = await _base_stop("--port", str(tmp_path / "nothing"))
    assert code == os.EX_UNAVAILABLE
    assert "cannot open the base's port" in out
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    code, out = await _base_stop("--config", str(bad))
    assert code == os.EX_CONFIG
    assert str(bad) in out


def test_base_stop_imports_nothing_heavy(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(f"name: lyon\ndevices:\n  base:\n    port: {tmp_path / 'absent'}\n")
    probe = (
        "import sys, robotd.cli\n"
        f"code = robotd.cli.run(['base', 'stop', '--config', {str(cfg)!r}])\n"
        "heavy = {'asyncio', 'numpy', 'numba', 'pydantic', 'foxglove'}\n"
        "print(code, sorted(heavy & {m.split('.')[0] for m in sys.modules}))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=True,
    )
    assert result.stdout.split("\n")[-2] == f"{os.EX_UNAVAILABLE} []"
