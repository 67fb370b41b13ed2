"""RPLidar codec (protocols.md §1 vectors, property tests) and the driver against the emulator
over real ptys: geometry, startup flow, motor control, timeouts, reconnection, corruption,
revolutions of changing length, a silent lidar reported down, express on an old firmware."""

from __future__ import annotations

import asyncio
import itertools
import math
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from robotd.config import RobotConfig
from robotd.drivers.rplidar.plugin import (
    RplidarPlugin,
)
from robotd.drivers.rplidar.protocol import (
    EXPRESS_DESCRIPTOR,
    HEALTH_DESCRIPTOR,
    INFO_DESCRIPTOR,
    MAX_EXPRESS_MM,
    SAMPLERATE_DESCRIPTOR,
    SCAN_DESCRIPTOR,
    Capsule,
    CapsuleDecoder,
    Cmd,
    Descriptor,
    DeviceInfo,
    Health,
    Request,
    RequestParser,
    SampleDecoder,
    SampleRate,
    Samples,
    capsule_samples,
    encode_motor_pwm,
    encode_request,
    encode_samples,
    find_descriptor,
    frame_offsets,
    frame_offsets_reference,
)
from robotd.drivers.rplidar.revolutions import (
    Revolution,
    RevolutionAssembler,
    concat,
    in_sequence,
    revolution_to_scan,
)
from robotd.messages import DEVICE, SCAN, Scan
from robotd.plugins import PluginContext
from robotd.sim.pty import LineNoise, PtyPort
from robotd.sim.rplidar_emu import RplidarEmulator
from robotd.sim.scripted import RoomLidar
from tests.drivers.support import WAIT_S, device_event, running

# ------------------------------------------------------------------ vectors (§1.2-1.8)


@pytest.mark.parametrize(
    ("cmd", "payload", "wire"),
    [
        (0xF0, bytes.fromhex("9402"), "A5 F0 02 94 02 C1"),
        (0xF0, bytes(2), "A5 F0 02 00 00 57"),
        (0x82, bytes(5), "A5 82 05 00 00 00 00 00 22"),
        (0xFF, bytes(4), "A5 FF 04 00 00 00 00 5E"),
        (0x84, bytes.fromhex("7C000000"), "A5 84 04 7C 00 00 00 59"),
        (0x52, b"", "A5 52"),
    ],
)
def test_request_vectors(cmd: int, payload: bytes, wire: str) -> None:
    assert encode_request(cmd, payload) == bytes.fromhex(wire)
    assert RequestParser().feed(bytes.fromhex(wire)) == [Request(cmd, payload)]


def test_motor_pwm_vector() -> None:
    assert encode_motor_pwm(660) == bytes.fromhex("A5 F0 02 94 02 C1")
    with pytest.raises(ValueError, match="PWM"):
        encode_motor_pwm(1024)


@pytest.mark.parametrize(
    ("descriptor", "wire"),
    [
        (INFO_DESCRIPTOR, "A5 5A 14 00 00 00 04"),
        (HEALTH_DESCRIPTOR, "A5 5A 03 00 00 00 06"),
        (SAMPLERATE_DESCRIPTOR, "A5 5A 04 00 00 00 15"),
        (SCAN_DESCRIPTOR, "A5 5A 05 00 00 40 81"),
        (Descriptor(84, 1, 0x82), "A5 5A 54 00 00 40 82"),
    ],
)
def test_descriptor_vectors(descriptor: Descriptor, wire: str) -> None:
    assert descriptor.encode() == bytes.fromhex(wire)
    assert Descriptor.decode(bytes.fromhex(wire)) == descriptor


def test_find_descriptor_skips_lookalikes() -> None:
    # A sample that happens to read A5 5A, then the real descriptor.
    buf = bytes.fromhex("00 A5 5A 01 02") + HEALTH_DESCRIPTOR.encode() + b"\x00\x00\x00"
    at, drop = find_descriptor(buf, HEALTH_DESCRIPTOR)
    assert at == 5
    assert drop == 5
    assert find_descriptor(b"\x01\x02\xa5\x5a", HEALTH_DESCRIPTOR) == (-1, 2)


def test_payloads_round_trip() -> None:
    info = DeviceInfo(0x18, (1, 29), 7, bytes(range(16, 32)))
    raw = info.encode()
    assert raw[:4] == bytes((0x18, 29, 1, 7))
    assert DeviceInfo.decode(raw) == info
    assert info.model_name == "A1M8"
    assert info.serial_hex == "101112131415161718191A1B1C1D1E1F"
    # error_code is little-endian: 02 01 -> 0x0102 (the PyPI clients read 513).
    assert Health.decode(bytes((1, 0x02, 0x01))) == Health(1, 0x0102)
    assert Health(2, 0x0102).encode() == bytes((2, 0x02, 0x01))
    assert SampleRate.decode(SampleRate(476, 238).encode()) == SampleRate(476, 238)


def test_sample_vectors() -> None:
    wire = bytes.fromhex("3D 01 2D 71 17 BE FF B3 00 00")
    s = SampleDecoder().feed(wire)
    assert s.start.tolist() == [True, False]
    assert s.quality.tolist() == [15, 47]
    assert s.angle_deg.tolist() == [90.0, 359.984375]
    assert s.distance_mm.tolist() == [1500.25, 0.0]
    assert encode_samples([1, 0], [15, 47], [90.0, 359.984375], [1500.25, 0.0]) == wire


# ------------------------------------------------------------------ property tests

sample_lists = st.lists(
    st.tuples(
        st.booleans(),
        st.integers(0, 63),
        st.integers(0, 360 * 64 - 1),
        st.integers(0, 0xFFFF),
    ),
    min_size=1,
    max_size=200,
)


def _encode(samples: list[tuple[bool, int, int, int]]) -> bytes:
    s, q, a, d = zip(*samples, strict=True)
    return encode_samples(s, q, np.array(a) / 64.0, np.array(d) / 4.0)


@given(sample_lists)
def test_samples_round_trip_exactly_in_q6_q2(samples: list[tuple[bool, int, int, int]]) -> None:
    out = SampleDecoder().feed(_encode(samples))
    assert out.start.tolist() == [x[0] for x in samples]
    assert out.quality.tolist() == [x[1] for x in samples]
    assert (out.angle_deg * 64).astype(int).tolist() == [x[2] for x in samples]
    assert (out.distance_mm * 4).astype(int).tolist() == [x[3] for x in samples]


@given(st.binary(max_size=600))
def test_vectorised_resync_matches_the_byte_wise_rule(data: bytes) -> None:
    offsets, consumed, skipped = frame_offsets(np.frombuffer(data, dtype=np.uint8))
    ref_offsets, ref_consumed, ref_skipped = frame_offsets_reference(data)
    assert offsets.tolist() == ref_offsets
    assert skipped == ref_skipped
    assert consumed == ref_consumed


def _lost_to_garbage(good: bytes, garbage: bytes, cuts: list[int]) -> int:
    """How many leading samples of ``good`` do not come out after ``garbage`` + ``good``."""
    stream = garbage + good
    decoder = SampleDecoder()
    parts, prev = [], 0
    for cut in [*cuts, len(stream)]:
        parts.append(decoder.feed(stream[prev:cut]))
        prev = cut
    got = [(a, d) for p in parts for a, d in zip(p.angle_deg, p.distance_mm, strict=True)]
    ref = SampleDecoder().feed(good)
    want = list(zip(ref.angle_deg, ref.distance_mm, strict=True))
    # Once realigned, every remaining sample comes out exactly.
    return next(k for k in range(len(want) + 1) if got[len(got) - (len(want) - k) :] == want[k:])


def test_resync_after_garbage_costs_a_few_samples() -> None:
    """On realistic streams (a room seen from random places), garbage costs a few samples.

    The SDK rule checks only 3 bits per sample, so a misaligned reading can go on while the
    shifted bytes happen to pass; sample values can make that last (hypothesis found a room
    costing 29). Fixed seed: this measures the distribution, it is not a random test.
    """
    rng = random.Random(1234)
    lost = []
    for _ in range(300):
        room = RoomLidar(x=rng.uniform(0.3, 4.7), y=rng.uniform(0.3, 3.7), yaw=rng.uniform(-3, 3))
        rev = room.revolution(0.0)
        order = np.roll(np.arange(360), -rng.randrange(360))
        good = encode_samples(
            order == 0, rev.quality[order], rev.angles_deg[order], rev.distances_mm[order]
        )
        garbage = rng.randbytes(rng.randint(1, 64))
        cuts = sorted(rng.randrange(len(garbage) + len(good)) for _ in range(3))
        lost.append(_lost_to_garbage(good, garbage, cuts))
    assert np.median(lost) <= 2
    assert np.percentile(lost, 95) <= 10
    assert max(lost) <= 40


@given(sample_lists, st.binary(min_size=1, max_size=64), st.data())
def test_garbage_then_any_samples_never_breaks_the_decoder(
    samples: list[tuple[bool, int, int, int]], garbage: bytes, data: st.DataObject
) -> None:
    good = _encode(samples)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(garbage) + len(good)), max_size=6)))
    lost = _lost_to_garbage(good, garbage, cuts)
    assert 0 <= lost <= len(samples)


@given(
    st.lists(
        st.tuples(st.sampled_from([0x25, 0x40, 0x20, 0x50, 0x52, 0x59]), st.just(b""))
        | st.tuples(st.sampled_from([0xF0, 0xFF, 0x84]), st.binary(max_size=8)),
        max_size=10,
    ),
    st.binary(max_size=20).filter(lambda b: 0xA5 not in b),
)
def test_request_parser_round_trip_and_garbage(
    requests: list[tuple[int, bytes]], garbage: bytes
) -> None:
    wire = garbage + b"".join(encode_request(c, p) for c, p in requests)
    parser = RequestParser()
    got = [r for b in wire for r in parser.feed(bytes((b,)))]
    assert got == [Request(c, p) for c, p in requests]
    assert parser.bytes_skipped == len(garbage)


def test_request_parser_drops_bad_checksum() -> None:
    bad = bytearray(encode_motor_pwm(660))
    bad[-1] ^= 0x01
    parser = RequestParser()
    assert parser.feed(bytes(bad) + encode_request(Cmd.GET_HEALTH)) == [Request(Cmd.GET_HEALTH)]
    assert parser.bad_checksum == 1


def _samples(n: int, start_at: tuple[int, ...]) -> Samples:
    start = np.zeros(n, dtype=np.bool_)
    start[list(start_at)] = True
    return Samples(
        start,
        np.full(n, 10, np.uint8),
        np.linspace(0, 360, n, endpoint=False),
        np.full(n, 1000.0),
    )


def _turns(*lengths: int, first_from_deg: float = 0.0, flags: bool = True) -> Samples:
    """Consecutive turns of the given sample counts, as a lidar measures them: angles
    0..360 in each, S=1 on the first sample of each (``flags``); the first turn starts at
    ``first_from_deg`` (a partial turn)."""
    parts = []
    for k, n in enumerate(lengths):
        lo = first_from_deg if k == 0 else 0.0
        angles = lo + np.arange(n) * (360.0 - lo) / n
        start = np.zeros(n, dtype=np.bool_)
        start[0] = flags
        parts.append(Samples(start, np.full(n, 10, np.uint8), angles, np.full(n, 1000.0)))
    return concat(parts)


def test_assembler_cuts_at_start_flags_and_drops_partials() -> None:
    asm = RevolutionAssembler(min_samples=16)
    # 30 samples before the first S flag (dropped), then revolutions of 100 and 50.
    batch = _turns(30, 100, 50, 20, first_from_deg=250.0)
    batch.start[0] = False
    revs = asm.feed(batch[:100], 1.0) + asm.feed(batch[100:], 2.0)
    assert [len(r.samples) for r in revs] == [100, 50]
    assert revs[0].stamp == 1.0
    assert revs[0].scan_time == 1.0
    assert asm.dropped == 0
    # A revolution without a start flag for too long (a lost S bit, no turn) is dropped.
    asm2 = RevolutionAssembler(max_samples=150)
    assert asm2.feed(_samples(400, (0, 390)), 0.0) == []
    assert asm2.dropped == 1


def test_assembler_splits_a_revolution_whose_start_flag_was_lost() -> None:
    asm = RevolutionAssembler()
    batch = _turns(360, 360, 360, 360, 360, 180, 180)
    batch.start[3 * 360] = False  # lost: turns 3 and 4 come as one run of 720
    got = asm.feed(batch, 0.0)
    # All six finished turns, the spurious-looking half turns included (true data).
    assert [len(r.samples) for r in got] == [360, 360, 360, 360, 360, 180]
    assert asm.split == 1
    assert asm.dropped == 0
    assert got[3].samples.angle_deg[0] == 0.0  # cut where the angle crossed 0°


def test_assembler_keeps_publishing_when_revolutions_change_length() -> None:
    # A short partial first turn, then full turns whose length follows the motor speed:
    # 10 Hz (200 samples at 2 kHz), slowing to 6 Hz (333); the old median rule dropped
    # every revolution after the partial one, and every one after a slowdown, for good.
    lengths = (60, 200, 200, 240, 280, 333, 333, 333, 200)
    asm = RevolutionAssembler()
    got = asm.feed(_turns(*lengths, 40, first_from_deg=250.0), 0.0)
    assert [len(r.samples) for r in got] == list(lengths)
    assert asm.dropped == 0
    asm.reset()
    assert asm.feed(_turns(360, 360, 360), 1.0)[0].stamp == 1.0


def test_assembler_cuts_turns_when_start_flags_stop_coming() -> None:
    asm = RevolutionAssembler(max_samples=1000)
    batch = _turns(*(360,) * 8, flags=False)
    batch.start[0] = True  # the first, then none
    got = [r for i in range(0, len(batch), 100) for r in asm.feed(batch[i : i + 100], float(i))]
    assert len(got) >= 4
    assert all(len(r.samples) == 360 for r in got)
    assert all(b.stamp > a.stamp for a, b in itertools.pairwise(got))
    assert asm.dropped == 0


def test_assembler_ignores_a_start_flag_on_a_bogus_sample() -> None:
    batch = _turns(360, 360, 10)
    batch.start[500] = True
    batch.angle_deg[500] = 17.0  # a misaligned decode: random angle, S set
    got = RevolutionAssembler().feed(batch, 0.0)
    assert [len(r.samples) for r in got] == [360, 360]


def test_scan_is_counter_clockwise_in_base_link_with_mount_yaw() -> None:
    angle_cw = np.array([0.0, 90.0, 180.0, 270.0])
    samples = Samples(
        np.array([True, False, False, False]),
        np.full(4, 20, np.uint8),
        angle_cw,
        np.array([1000.0, 0.0, 50.0, 20000.0]),
    )
    scan = revolution_to_scan(Revolution(5.0, 0.2, samples), 90.0, 0.15, 12.0)
    # cw 0 -> +90° ccw (the yaw); cw 90 -> 0; cw 180 -> -90; cw 270 -> -180.
    assert np.allclose(scan.angles, np.deg2rad([-180.0, -90.0, 0.0, 90.0]))
    assert np.all(np.diff(scan.angles) > 0)
    assert scan.ranges.tolist() == [20.0, 0.05, 0.0, 1.0]
    assert scan.valid.tolist() == [False, False, False, True]  # too far, too near, no return
    assert scan.stamp == 5.0
    assert scan.scan_time == 0.2


def test_out_of_sequence_samples_are_flagged() -> None:
    angles = np.arange(0.0, 360.0, 1.0)
    angles[100] = 250.0  # a bogus sample in the middle
    angles[200:202] = [17.0, 301.0]  # two in a row
    ok = in_sequence(angles)
    assert np.flatnonzero(~ok).tolist() == [100, 200, 201]
    assert in_sequence(np.array([359.5, 0.5, 1.5])).all()  # across the wrap
    assert in_sequence(np.array([10.0, 4.0, 11.0])).all()  # express compensation steps back
    assert not in_sequence(np.array([10.0])).any()


def test_scan_from_an_off_centre_lidar_gives_exact_points() -> None:
    rng = np.random.default_rng(2)
    angle_cw = np.sort(rng.uniform(0, 360, 50))
    dist = rng.uniform(200, 5000, 50)
    samples = Samples(np.arange(50) == 0, np.full(50, 9, np.uint8), angle_cw, dist)
    scan = revolution_to_scan(Revolution(0.0, 0.1, samples), 20.0, 0.15, 12.0, -0.1, 0.05)
    a = np.deg2rad(20.0 - angle_cw)
    want = np.column_stack((-0.1 + dist / 1000 * np.cos(a), 0.05 + dist / 1000 * np.sin(a)))
    got = scan.points()
    assert got.shape == want.shape
    order = np.lexsort((want[:, 1], want[:, 0]))
    order_got = np.lexsort((got[:, 1], got[:, 0]))
    assert np.allclose(got[order_got], want[order])


# ------------------------------------------------------------------ driver vs emulator


def _config(robot_config: Callable[..., RobotConfig], port: PtyPort, **lidar: Any) -> RobotConfig:
    section = {"port": port.path, "sample_timeout_s": 0.5, "request_timeout_s": 0.3}
    section.update(lidar)
    section.setdefault("reconnect_max_s", 0.2)
    return robot_config(devices={"lidar": section})


def _check_geometry(scan: Scan, room: RoomLidar, mount_yaw_deg: float) -> None:
    phi = scan.angles - math.radians(mount_yaw_deg) + room.yaw
    truth = room.ray_distance(phi)
    assert scan.valid.sum() >= 0.9 * len(scan)
    assert np.all(np.abs(scan.ranges[scan.valid] - truth[scan.valid]) < 0.0002)


async def _scans(sub: Any, n: int) -> list[Scan]:
    async with asyncio.timeout(WAIT_S):
        return [await sub.get() for _ in range(n)]


async def test_driver_publishes_scans_in_base_link(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(x=1.0, y=1.2, yaw=0.4, scan_rate_hz=10.0)
    emu = RplidarEmulator(room)
    robot = _config(robot_config, port, mount_yaw_deg=30.0)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    devices = ctx.bus.subscribe(DEVICE)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await device_event(devices, "lidar", True)
        scans = await _scans(sub, 3)
    for scan in scans:
        assert len(scan) == 360
        assert (~scan.valid).sum() == 9  # every 40th sample has no return
        _check_geometry(scan, room, 30.0)
    assert scans[1].stamp > scans[0].stamp
    assert scans[1].scan_time > 0.0  # time to the next revolution's first sample
    assert plugin.info is not None
    assert plugin.info.model_name == "A1M8"
    assert plugin.stats.bytes_skipped == 0
    cmds = [r.cmd for r in emu.commands]
    assert cmds[:2] == [Cmd.GET_HEALTH, Cmd.GET_INFO]
    assert Cmd.GET_ACC_BOARD_FLAG not in cmds  # an A1 is not asked (§1.5)
    assert Cmd.SCAN in cmds
    port.close()


async def test_a2_motor_through_pwm_and_stop_on_shutdown(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0), model="A2")
    robot = _config(robot_config, port, model="A2", motor_pwm=700)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    serve = asyncio.create_task(emu.serve(port), name="emu")
    async with running(plugin.run(ctx)):
        await _scans(sub, 1)
        assert emu.pwm == 700
    async with asyncio.timeout(WAIT_S):
        await emu.changes.wait_until(lambda: emu.pwm == 0)
    cmds = [r.cmd for r in emu.commands]
    assert Cmd.GET_ACC_BOARD_FLAG in cmds
    assert cmds[-2:] == [Cmd.STOP, Cmd.SET_MOTOR_PWM]
    serve.cancel()
    await asyncio.gather(serve, return_exceptions=True)
    port.close()


async def test_protection_stop_is_reset_and_the_banner_flushed(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    emu.health = Health(2, 0x0102)
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        scans = await _scans(sub, 2)
    cmds = [r.cmd for r in emu.commands]
    assert cmds[:3] == [Cmd.GET_HEALTH, Cmd.RESET, Cmd.GET_HEALTH]
    assert plugin.stats.resets == 1
    assert plugin.health == Health(0, 0)
    assert plugin.stats.connects == 1
    assert all(len(s) == 360 for s in scans)
    port.close()


async def test_persistent_protection_stop_reports_the_device_down(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar())
    emu.health = Health(2, 7)
    emu.stuck_error = True
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    devices = ctx.bus.subscribe(DEVICE)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        ev = await device_event(devices, "lidar", False)
        assert "protection stop" in ev.detail
        # ... and keeps retrying; once the fault clears it streams.
        emu.stuck_error = False
        await device_event(devices, "lidar", True)
    assert plugin.stats.connects >= 2
    port.close()


async def test_sample_timeout_rechecks_health_and_restarts_the_scan(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    robot = _config(robot_config, port, sample_timeout_s=0.2)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await _scans(sub, 1)
        emu.interrupt_scan()
        health_before = plugin.stats.health_checks
        await _scans(sub, 2)
        # The scans after the interruption came from a restarted SCAN on the same port.
        assert plugin.stats.sample_timeouts >= 1
        assert plugin.stats.health_checks > health_before
    assert plugin.stats.connects == 1
    assert [r.cmd for r in emu.commands].count(Cmd.SCAN) >= 2
    port.close()


async def test_stalled_lidar_is_reopened(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    robot = _config(robot_config, port, sample_timeout_s=0.2)
    ctx = make_ctx(robot)
    devices = ctx.bus.subscribe(DEVICE)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await device_event(devices, "lidar", True)
        emu.freeze()
        ev = await device_event(devices, "lidar", False)
        assert ev.detail.startswith("no revolution for")  # silent: down at once
        ev = await device_event(devices, "lidar", False)
        assert "no answer" in ev.detail  # then the health check stalls: reopened
        emu.thaw()
        await device_event(devices, "lidar", True)
    assert plugin.stats.connects >= 2
    port.close()


async def test_vanished_port_is_reopened(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    devices = ctx.bus.subscribe(DEVICE)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await device_event(devices, "lidar", True)
        port.vanish()
        await device_event(devices, "lidar", False)
        assert not port.present
        port.reappear()
        await device_event(devices, "lidar", True)
        while sub.get_nowait() is not None:
            pass
        scan = (await _scans(sub, 1))[0]
    assert len(scan) == 360
    assert plugin.stats.connects >= 2
    port.close()


async def test_line_noise_to_the_driver_costs_only_damaged_revolutions(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(scan_rate_hz=20.0, invalid_every=0)
    emu = RplidarEmulator(room)
    noise = LineNoise(seed=3, rate=0.08)
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN, maxsize=256)
    devices = ctx.bus.subscribe(DEVICE)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)) as tasks:
        await device_event(devices, "lidar", True)
        port.corrupt_out = noise
        sent_before = emu.revolutions_sent
        async with asyncio.timeout(WAIT_S):
            await emu.changes.wait_until(lambda: emu.revolutions_sent >= sent_before + 40)
        port.corrupt_out = None
        sent = emu.revolutions_sent - sent_before
        assert not any(t.done() for t in tasks)  # nothing crashed
    scans = []
    while (s := sub.get_nowait()) is not None:
        scans.append(s)
    intact = 0
    wrong_valid = valid_points = 0
    for scan in scans:
        phi = scan.angles + room.yaw
        error = np.abs(scan.ranges - room.ray_distance(phi))
        if len(scan) == 360 and np.all(error < 0.0002):
            intact += 1
        valid_points += int(scan.valid.sum())
        wrong_valid += int((scan.valid & (error > 0.01)).sum())
    # Bogus samples decoded during a resync are mostly marked invalid; what remains is a
    # flipped distance bit (SCAN samples have no checksum).
    assert plugin.stats.samples_out_of_sequence > 0
    assert wrong_valid <= 0.002 * valid_points
    assert noise.faults >= 5
    assert plugin.stats.bytes_skipped > 0
    # Each fault hits one burst of one revolution; a resync across a revolution boundary
    # can cost its neighbour too. Every other revolution arrives intact.
    assert intact >= sent - 2 * noise.faults - 2
    assert plugin.stats.connects == 1
    port.close()


async def test_line_noise_to_the_lidar_is_survived(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    # Damage the first few requests the lidar receives, every way LineNoise knows.
    damaged = 0
    rng = random.Random(5)

    def corrupt_requests(data: bytes) -> bytes:
        nonlocal damaged
        if damaged >= 4:
            return data
        damaged += 1
        buf = bytearray(data)
        buf[rng.randrange(len(buf))] ^= 0x10  # flips A5 or the command byte
        return bytes(rng.randbytes(3)) + bytes(buf)

    port.corrupt_in = corrupt_requests
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        scans = await _scans(sub, 2)
    assert damaged == 4
    assert plugin.stats.link_errors >= 1  # unanswered requests: reopened and retried
    assert all(len(s) == 360 for s in scans)
    port.close()


@settings(deadline=None, max_examples=30)
@given(st.integers(0, 2**32 - 1))
def test_decoders_account_for_every_random_byte(seed: int) -> None:
    """Random bytes never raise, and every byte is a sample, skipped, or still buffered."""
    rng = random.Random(seed)
    decoder, capsules = SampleDecoder(), CapsuleDecoder()
    asm = RevolutionAssembler()
    fed = 0
    for i in range(20):
        chunk = rng.randbytes(rng.randint(0, 300))
        fed += len(chunk)
        asm.feed(decoder.feed(chunk), float(i))
        asm.feed(capsules.feed(chunk), float(i))
    assert fed == 5 * decoder.samples + decoder.bytes_skipped + len(decoder._buf)
    assert fed == 84 * capsules.capsules + capsules.bytes_skipped + len(capsules._buf)


# ------------------------------------------------------------------ EXPRESS_SCAN (§1.9)

capsule_fields = st.tuples(
    st.integers(0, 360 * 64 - 1),
    st.booleans(),
    st.lists(st.integers(0, MAX_EXPRESS_MM), min_size=32, max_size=32),
    st.lists(st.integers(0, 63), min_size=32, max_size=32),
)


@given(capsule_fields)
def test_capsule_round_trip(fields: tuple[int, bool, list[int], list[int]]) -> None:
    start, new_scan, dist, dth = fields
    cap = Capsule(start, new_scan, np.array(dist), np.array(dth))
    raw = cap.encode()
    assert len(raw) == 84
    assert raw[0] >> 4 == 0xA
    assert raw[1] >> 4 == 0x5
    back = Capsule.decode(raw)
    assert back is not None
    assert (back.start_q6, back.new_scan) == (start, new_scan)
    assert back.distance_mm.tolist() == dist
    assert back.dtheta_q3.tolist() == dth
    damaged = bytearray(raw)
    damaged[40] ^= 0x04
    assert Capsule.decode(damaged) is None


def test_express_request_vector() -> None:
    assert encode_request(Cmd.EXPRESS_SCAN, bytes(5)) == bytes.fromhex("A5 82 05 00 00 00 00 00 22")
    assert EXPRESS_DESCRIPTOR.encode() == bytes.fromhex("A5 5A 54 00 00 40 82")


def test_capsule_angles_interpolate_to_the_next_start_minus_dtheta() -> None:
    dth = np.zeros(32, dtype=np.int64)
    dth[3] = 12  # 1.5°
    cap = Capsule(350 * 64, False, np.arange(32), dth)
    angle, raw, dist = capsule_samples(cap, 6 * 64)  # Δ = 16° across the wrap
    assert raw[:4].tolist() == [350.0, 350.5, 351.0, 351.5]
    assert angle[3] == pytest.approx(350.0)
    assert raw[20] == pytest.approx(0.0)
    assert dist.tolist() == list(range(32))


def _express_stream(revolutions: int) -> tuple[bytes, RoomLidar]:
    room = RoomLidar(invalid_every=0)
    caps = []
    n = 360 * revolutions
    angles = np.tile(room.revolution(0.0).angles_deg, revolutions)
    dists = np.tile(room.revolution(0.0).distances_mm, revolutions)
    for i in range(0, n - 31, 32):
        caps.append(
            Capsule(
                round(angles[i] * 64) % 23040,
                i == 0,
                np.round(dists[i : i + 32]).astype(np.int64),
                np.zeros(32, np.int64),
            )
        )
    return b"".join(c.encode() for c in caps), room


def test_capsule_decoder_yields_revolutions_and_resyncs() -> None:
    wire, room = _express_stream(5)
    damaged = bytearray(wire)
    damaged[5 * 84 + 30 : 5 * 84 + 30] = b"\xa5\x5a\x00"  # garbage inside capsule 5 (rev 0)
    damaged[27 * 84 + 3 + 40] ^= 0x04  # a flipped bit in capsule 27 (revolution 2)
    dec = CapsuleDecoder()
    asm = RevolutionAssembler()
    revs = []
    for i in range(0, len(damaged), 97):
        revs += asm.feed(dec.feed(bytes(damaged[i : i + 97])), float(i))
    assert dec.bad_checksum >= 1
    assert dec.bytes_skipped > 0
    assert dec.dropped == 2  # the capsule before each damaged one: its Δ is unknown
    # Revolutions 1 and 3 are whole; revolution 2 lost two capsules (64 samples).
    assert [len(r.samples) for r in revs] == [360, 360 - 64, 360]
    for rev in revs:
        assert rev.samples.start[0]
        truth = room.ray_distance(room.yaw - np.deg2rad(rev.samples.angle_deg)) * 1000.0
        assert np.all(np.abs(rev.samples.distance_mm - truth) <= 0.5)


async def test_driver_in_express_mode(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(x=3.0, y=1.0, yaw=-1.0, scan_rate_hz=10.0)
    emu = RplidarEmulator(room, model="A2")
    robot = _config(robot_config, port, scan_mode="express", model="A2", mount_yaw_deg=-45.0)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        scans = await _scans(sub, 2)
    assert Cmd.EXPRESS_SCAN in [r.cmd for r in emu.commands]
    for scan in scans:
        assert len(scan) == 360
        phi = scan.angles - math.radians(-45.0) + room.yaw
        truth = room.ray_distance(phi)
        assert np.all(np.abs(scan.ranges[scan.valid] - truth[scan.valid]) <= 0.0005)
    port.close()


async def test_noise_that_decodes_to_no_revolution_counts_as_a_stall(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    robot = _config(robot_config, port, sample_timeout_s=0.2)
    ctx = make_ctx(robot)
    devices = ctx.bus.subscribe(DEVICE)
    rng = random.Random(9)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await device_event(devices, "lidar", True)
        port.corrupt_out = lambda data: rng.randbytes(len(data))  # bytes flow, all garbage
        await device_event(devices, "lidar", False)
        assert plugin.stats.sample_timeouts >= 1
        port.corrupt_out = None
        await device_event(devices, "lidar", True)
    port.close()


async def test_driver_keeps_publishing_as_the_motor_slows_after_a_partial_first_turn(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    # The old assembler published the short first revolution and dropped every later one,
    # and after a slowdown from 10 to 6 Hz dropped every revolution for good.
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(scan_rate_hz=20.0, invalid_every=0)
    emu = RplidarEmulator(room, motor=lambda t: 1.0 if t < 0.6 else 0.6, partial_first=True)
    robot = _config(robot_config, port)
    ctx = make_ctx(robot)
    sub = ctx.bus.subscribe(SCAN, maxsize=256)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        scans = await _scans(sub, 14)
    lengths = [len(s) for s in scans]
    assert lengths[0] < 360  # the partial first turn, published: true data
    assert 360 in lengths
    assert lengths[-1] == 600  # slower motor, same sample rate: longer turns, all kept
    assert plugin.stats.revolutions_dropped == 0
    for scan in scans:
        phi = scan.angles + room.yaw
        assert np.all(np.abs(scan.ranges - room.ray_distance(phi)) < 0.0002)
    port.close()


async def test_a_silent_lidar_is_reported_down_and_up_again(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=10.0))
    robot = _config(robot_config, port, sample_timeout_s=0.3)
    ctx = make_ctx(robot)
    devices = ctx.bus.subscribe(DEVICE)
    sub = ctx.bus.subscribe(SCAN)
    plugin = RplidarPlugin(robot)
    async with running(emu.serve(port), plugin.run(ctx)):
        await device_event(devices, "lidar", True)
        emu.interrupt_scan()  # the port stays, the samples stop
        ev = await device_event(devices, "lidar", False)
        assert ev.detail.startswith("no revolution for")
        await device_event(devices, "lidar", True)  # the restarted scan brings it back
        while sub.get_nowait() is not None:
            pass
        await _scans(sub, 1)
    assert plugin.stats.connects == 1
    port.close()


async def test_an_old_a1_set_to_express_scans_in_standard_mode(
    tmp_path: Path,
    robot_config: Callable[..., RobotConfig],
    make_ctx: Callable[..., PluginContext],
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(scan_rate_hz=10.0)
    emu = RplidarEmulator(room, model="A1-fw1.15")
    robot = _config(robot_config, port, scan_mode="express")
    plugin = RplidarPlugin(robot)
    with capture_logs() as logs:
        ctx = make_ctx(robot)  # its logger bound inside the capture
        sub = ctx.bus.subscribe(SCAN)
        async with running(emu.serve(port), plugin.run(ctx)):
            scans = await _scans(sub, 2)
    cmds = [r.cmd for r in emu.commands]
    assert Cmd.EXPRESS_SCAN not in cmds  # firmware 1.15: not asked (it would never scan)
    assert Cmd.GET_SAMPLERATE not in cmds
    assert Cmd.SCAN in cmds
    assert not plugin.express
    assert all(len(s) == 360 for s in scans)
    assert [e["event"] for e in logs].count(
        "lidar firmware has no EXPRESS_SCAN (needs 1.17): standard scan instead"
    ) == 1
    port.close()
