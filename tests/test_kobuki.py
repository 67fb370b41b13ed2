"""Kobuki codec (protocols.md §2 vectors, property tests), odometry, and the driver against
the emulator over real ptys: odometry, bumpers, deadman, limits, link loss, corruption."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from robotd.config import RobotConfig
from robotd.drivers.kobuki.motion import (
    DiffDriveOdometry,
)
from robotd.drivers.kobuki.plugin import (
    KobukiPlugin,
)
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
    velocity_to_base_control,
)
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    DEVICE,
    ODOM,
    BumperBits,
    CliffBits,
    VelocityCommand,
)
from robotd.plugins import PluginContext
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import PtyPort
from robotd.sim.scripted import UnicycleBase
from tests.drivers_support import WAIT_S, LineNoise, device_event, running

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
        bytes((0x03, 3, 1, 2, 3))  # docking IR: unknown to us, skipped by SUBLEN
        + core
        + bytes((0x04, 3, 0, 0, 0))  # inertia with the wrong SUBLEN
        + Version(1, 2, 0).encode(0x0B)
        + bytes((0x0A, 2, 4, 0))  # old-firmware 2-byte hardware version
        + bytes((0x13, 12))  # UDID running past the end
    )
    fb = decode_feedback(payload)
    assert fb.core == CoreSensors(1, 0, 0, 0, 5, 6)
    assert fb.inertia is None
    assert fb.firmware == Version(1, 2, 0)
    assert fb.hardware == Version(0, 0, 4)
    assert fb.udid is None
    assert fb.malformed == 2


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
    if rescan:
        # Only the damaged packet is lost.
        assert got == payloads[:i] + payloads[i + 1 :] + SENTINELS
    else:
        # kobuki_core: also whatever the damaged LEN swallowed, never more than 256 bytes.
        assert got[:i] == payloads[:i]
        assert got[-20:] == SENTINELS[-20:]
        assert set(got) <= set(payloads) | set(SENTINELS)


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
    odo.rebase()  # reconnect: pose kept, new baselines
    odo.update(CoreSensors(500, 0, 0, 0, 7, 7), Inertia(3000, 0))
    assert odo.theta == pytest.approx(math.radians(10.0))


# ------------------------------------------------------------------ driver vs emulator


def _config(robot_config: Callable[..., RobotConfig], port: PtyPort, **base: Any) -> RobotConfig:
    section: dict[str, Any] = {"port": port.path, "reopen_after_s": 0.3, "reconnect_max_s": 0.2}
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
