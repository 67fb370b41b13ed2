"""The emulators checked from the outside: the independent PyPI client ``rplidar``
(rplidar-roboticia 0.9.5) against the lidar emulator, raw frames against the Kobuki one,
the pty pair's unplug / replug, what real devices add (motor drift, a partial first turn, an
old A1, a power-cycled base) and the fault hooks the simulator's injector calls."""

from __future__ import annotations

import asyncio
import errno
import itertools
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rplidar  # rplidar-roboticia

from robotd.drivers.kobuki.protocol import (
    BaseControl,
    FeedbackPacket,
    PacketFinder,
    Version,
    decode_feedback,
    encode_base_control,
    encode_request_extra,
    encode_sound_sequence,
)
from robotd.drivers.rplidar.protocol import (
    ACC_BOARD_DESCRIPTOR,
    HEALTH_DESCRIPTOR,
    SCAN_DESCRIPTOR,
    Cmd,
    DeviceInfo,
    Health,
    SampleDecoder,
    encode_motor_pwm,
    encode_request,
)
from robotd.drivers.serial import PortClosed, SerialPort
from robotd.sim.emulators import Emulators
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import PtyPort
from robotd.sim.rplidar_emu import RplidarEmulator, battery_drift
from robotd.sim.scripted import RoomLidar, UnicycleBase
from tests.drivers.support import WAIT_S, running


def _tolerate_enotty(set_dtr: Callable[[bool], None]) -> Callable[[bool], None]:
    """The client toggles DTR for the A1 motor; a pty has no modem lines (protocols.md §3)."""

    def shim(level: bool) -> None:
        try:
            set_dtr(level)
        except OSError as exc:
            if exc.errno not in (errno.ENOTTY, errno.EINVAL):
                raise

    return shim


def _roboticia_session(path: str, n_scans: int) -> dict[str, Any]:
    """Blocking: what rplidar-roboticia reads from the device at ``path``."""
    lidar = rplidar.RPLidar(path, timeout=2)
    lidar._serial.setDTR = _tolerate_enotty(lidar._serial.setDTR)
    try:
        info = lidar.get_info()
        health = lidar.get_health()
        scans = []
        for scan in lidar.iter_scans():
            scans.append(scan)
            if len(scans) == n_scans:
                break
        lidar.stop()
        lidar.stop_motor()
    finally:
        lidar.disconnect()
    return {"info": info, "health": health, "scans": scans}


@pytest.mark.parametrize(
    ("model", "model_byte", "firmware", "hardware"),
    [("A1", 24, (1, 29), 7), ("A2", 0x28, (1, 27), 5)],
)
async def test_independent_client_reads_info_health_and_scans(
    tmp_path: Path, model: str, model_byte: int, firmware: tuple[int, int], hardware: int
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(x=1.7, y=2.2, yaw=-0.3, scan_rate_hz=10.0)
    emu = RplidarEmulator(room, model=model)  # the A2 streams once the client's PWM arrives
    async with running(emu.serve(port)):
        async with asyncio.timeout(WAIT_S):
            got = await asyncio.to_thread(_roboticia_session, port.path, 3)
        await emu.changes.wait_until(lambda: len(emu.commands) >= 7)
    assert got["info"] == {
        "model": model_byte,
        "firmware": firmware,
        "hardware": hardware,
        "serialnumber": "101112131415161718191A1B1C1D1E1F",
    }
    assert got["health"] == ("Good", 0)
    for scan in got["scans"]:
        assert len(scan) == 351  # 360 samples, every 40th without a return (dropped)
        _, angle_deg, dist_mm = np.array(scan).T
        truth = room.ray_distance(room.yaw - np.deg2rad(angle_deg)) * 1000.0
        assert np.max(np.abs(dist_mm - truth)) <= 0.125  # q2 rounding
        assert np.all(np.diff(angle_deg) > 0)
    cmds = [(r.cmd, r.payload) for r in emu.commands]
    assert cmds == [
        (Cmd.GET_INFO, b""),
        (Cmd.GET_HEALTH, b""),
        (Cmd.SET_MOTOR_PWM, (660).to_bytes(2, "little")),  # the client always sends it
        (Cmd.GET_HEALTH, b""),
        (Cmd.SCAN, b""),
        (Cmd.STOP, b""),
        (Cmd.SET_MOTOR_PWM, bytes(2)),
    ]
    port.close()


async def test_independent_client_shows_our_little_endian_health_code(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar())
    emu.health = Health(1, 0x0102)

    def health() -> Any:
        lidar = rplidar.RPLidar(port.path, timeout=2)
        try:
            return lidar.get_health()
        finally:
            lidar.disconnect()

    async with running(emu.serve(port)), asyncio.timeout(WAIT_S):
        got = await asyncio.to_thread(health)
    # 02 01 on the wire; the client's big-endian decoding reads 513 (protocols.md §1.6).
    assert got == ("Warning", 513)
    port.close()


class Host:
    """The host end of a pty, read and written raw (no driver logic)."""

    def __init__(self, path: str) -> None:
        self.port = SerialPort.open(path, 115200)
        self.rx = bytearray()

    async def read_until(self, predicate: Callable[[bytearray], bool]) -> bytes:
        async with asyncio.timeout(WAIT_S):
            while not predicate(self.rx):
                self.rx += await self.port.read()
        out = bytes(self.rx)
        self.rx.clear()
        return out

    async def exchange(self, request: bytes, reply_len: int) -> bytes:
        self.rx.clear()
        self.port.stream.discard_input()
        self.port.write(request)
        return await self.read_until(lambda b: len(b) >= reply_len)


async def test_a2_accessory_board_gates_samples_on_pwm(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=20.0), model="A2")
    async with running(emu.serve(port)):
        host = Host(port.path)
        reply = await host.exchange(encode_request(Cmd.GET_ACC_BOARD_FLAG, bytes(4)), 11)
        assert reply == ACC_BOARD_DESCRIPTOR.encode() + (1).to_bytes(4, "little")
        assert await host.exchange(encode_request(Cmd.SCAN), 7) == SCAN_DESCRIPTOR.encode()
        # No samples while the motor is off.
        assert emu.samples_sent == 0
        host.port.write(encode_motor_pwm(660))
        await host.read_until(lambda b: len(b) >= 5 * 100)
        assert emu.pwm == 660
        host.port.write(encode_request(Cmd.STOP))
        await emu.changes.wait_until(lambda: emu.commands[-1].cmd == Cmd.STOP)
        host.port.close()
    port.close()


async def test_a1_ignores_accessory_board_commands_and_resets_with_a_banner(
    tmp_path: Path,
) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar())
    emu.health = Health(2, 3)
    async with running(emu.serve(port)):
        host = Host(port.path)
        host.port.write(encode_request(Cmd.GET_ACC_BOARD_FLAG, bytes(4)) + encode_motor_pwm(660))
        reply = await host.exchange(encode_request(Cmd.GET_HEALTH), 10)
        assert reply == HEALTH_DESCRIPTOR.encode() + Health(2, 3).encode()  # nothing else
        host.port.write(encode_request(Cmd.RESET))
        banner = await host.read_until(lambda b: b.endswith(b"Model: 18\r\n"))
        assert banner.startswith(b"RP LIDAR System.\r\nFirmware Ver 1.29")
        reply = await host.exchange(encode_request(Cmd.GET_HEALTH), 10)
        assert reply[7:] == Health(0).encode()
        host.port.close()
    port.close()


async def test_scan_streams_revolutions_that_decode(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(scan_rate_hz=10.0)
    emu = RplidarEmulator(room)
    async with running(emu.serve(port)):
        host = Host(port.path)
        await host.exchange(encode_request(Cmd.SCAN), 7)
        data = await host.read_until(lambda b: len(b) >= 5 * 720)
        host.port.write(encode_request(Cmd.STOP))
        host.port.close()
    samples = SampleDecoder().feed(data)
    assert np.flatnonzero(samples.start)[:2].tolist() == [0, 360]
    assert samples.distance_mm[1] == pytest.approx(
        room.ray_distance(-np.deg2rad(1.0))[()] * 1000, abs=0.125
    )
    port.close()


async def test_kobuki_emulator_obeys_base_control_and_answers_request_extra(
    tmp_path: Path,
) -> None:
    port = PtyPort(tmp_path / "kobuki")
    base = UnicycleBase()
    emu = KobukiEmulator(base)
    async with running(emu.serve(port)):
        host = Host(port.path)
        host.port.write(
            encode_base_control(115, 1) + encode_request_extra(0x0B) + encode_sound_sequence(0)
        )
        await emu.changes.wait_until(lambda: emu.base_controls == 1)
        finder = PacketFinder()
        packets: list[FeedbackPacket] = []

        def have_extras(rx: bytearray) -> bool:
            packets.extend(decode_feedback(p) for p in finder.feed(bytes(rx)))
            rx.clear()
            return any(p.firmware is not None for p in packets) and len(packets) >= 3

        await host.read_until(have_extras)
        host.port.close()
    assert base.commands[0][1:] == (-115.0, 115.0)  # spin: ω = 2·115/230 = 1 rad/s
    assert emu.base_control == BaseControl(115, 1)
    assert emu.sounds == [0]
    assert emu.extra_requests == 1
    assert all(p.core is not None and p.inertia is not None for p in packets)
    extra = next(p for p in packets if p.firmware is not None)
    assert extra.hardware == Version(1, 0, 4)
    assert extra.firmware == Version(1, 2, 0)
    assert extra.udid == emu.udid
    assert sum(p.firmware is not None for p in packets) == 1  # once per request
    stamps = [p.core.timestamp_ms for p in packets if p.core is not None]
    assert all(0 < (b - a) & 0xFFFF < 100 for a, b in itertools.pairwise(stamps))
    port.close()


async def test_kobuki_emulator_reports_encoders_and_gyro_of_the_source(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "kobuki")
    base = UnicycleBase(heading=math.radians(-170.0))
    base.left_m = base.right_m = -0.01  # negative ticks wrap to u16
    emu = KobukiEmulator(base)
    fb = decode_feedback(emu.packet(0.0)[3:-1])
    assert fb.core is not None
    assert fb.inertia is not None
    assert fb.core.left_encoder == (-117) & 0xFFFF  # -0.01 m / 85.29 µm per tick
    assert fb.inertia.angle_cdeg == -17000
    port.close()


async def test_pty_port_unplug_and_replug(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "dev")
    first = os.readlink(port.path)
    host = SerialPort.open(port.path, 115200)
    port.vanish()
    with pytest.raises(OSError, match="could not open port"):
        SerialPort.open(port.path, 115200)
    with pytest.raises(PortClosed):
        async with asyncio.timeout(WAIT_S):
            await host.read()
    host.close()
    assert port.write(b"x") is False
    port.reappear()
    assert port.generation == 2
    host = SerialPort.open(port.path, 115200)
    port.write(b"hello")
    async with asyncio.timeout(WAIT_S):
        assert await host.read() == b"hello"
    host.write(b"back")
    async with asyncio.timeout(WAIT_S):
        assert await port.read() == b"back"
    assert os.readlink(port.path).startswith("/dev/pts/")
    assert first.startswith("/dev/pts/")
    host.close()
    port.close()


# ------------------------------------------------------------------ what real devices add


async def test_revolution_lengths_follow_the_motor_and_the_first_is_partial(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    room = RoomLidar(scan_rate_hz=20.0, invalid_every=0)
    # 20 Hz nominal, slowing to 12 Hz after 0.3 s: 360 then 600 samples a turn.
    emu = RplidarEmulator(room, motor=lambda t: 1.0 if t < 0.3 else 0.6, partial_first=True, seed=4)
    async with running(emu.serve(port)):
        host = Host(port.path)
        await host.exchange(encode_request(Cmd.SCAN), 7)
        data = await host.read_until(lambda b: len(b) >= 5 * 4800)
        host.port.write(encode_request(Cmd.STOP))
        host.port.close()
    samples = SampleDecoder().feed(data)
    starts = np.flatnonzero(samples.start).tolist()
    lengths = [b - a for a, b in itertools.pairwise(starts)]
    assert starts[0] == 0
    assert 0 < lengths[0] < 360  # where the head happened to be
    assert samples.angle_deg[0] > 0.0
    assert 360 in lengths
    assert 600 in lengths
    # Every sample is one of the source's, unchanged: the geometry stays exact.
    truth = room.ray_distance(room.yaw - np.deg2rad(samples.angle_deg)) * 1000.0
    assert np.all(np.abs(samples.distance_mm - truth) <= 0.125)
    port.close()


def test_battery_drift_slows_the_motor() -> None:
    speed = battery_drift(droop_per_min=0.1, wobble=0.0)
    assert speed(0.0) == pytest.approx(1.0)
    assert speed(60.0) == pytest.approx(0.9)
    assert speed(3600.0) == pytest.approx(1.0 / 3.0)  # never stops


async def test_an_old_a1_ignores_samplerate_and_express_scan(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=20.0), model="A1-fw1.15")
    async with running(emu.serve(port)):
        host = Host(port.path)
        reply = await host.exchange(encode_request(Cmd.GET_INFO), 27)
        assert DeviceInfo.decode(reply[7:27]).firmware == (1, 15)
        host.port.write(encode_request(Cmd.GET_SAMPLERATE))
        host.port.write(encode_request(Cmd.EXPRESS_SCAN, bytes(5)))
        await emu.changes.wait_until(lambda: len(emu.commands) == 3)
        await asyncio.sleep(0.1)
        assert host.port.read_available() == b""  # no answer to either
        assert await host.exchange(encode_request(Cmd.SCAN), 7) == SCAN_DESCRIPTOR.encode()
        await host.read_until(lambda b: len(b) >= 5 * 100)  # standard SCAN works
        host.port.write(encode_request(Cmd.STOP))
        host.port.close()
    port.close()


async def test_an_unplugged_lidar_loses_its_power(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "rplidar")
    emu = RplidarEmulator(RoomLidar(scan_rate_hz=20.0))
    async with running(emu.serve(port)):
        host = Host(port.path)
        await host.exchange(encode_request(Cmd.SCAN), 7)
        await emu.changes.wait_until(lambda: emu.revolutions_sent >= 1)
        port.vanish()
        host.port.close()
        sent = emu.samples_sent
        port.reappear()
        host = Host(port.path)
        await asyncio.sleep(0.2)  # a powered lidar would have sent 1,400 samples by now
        assert emu.samples_sent <= sent + 400  # what was in flight at the unplug, no more
        reply = await host.exchange(encode_request(Cmd.GET_HEALTH), 10)
        assert reply[:7] == HEALTH_DESCRIPTOR.encode()
        host.port.close()
    port.close()


async def test_kobuki_power_cycle_restarts_its_counters(tmp_path: Path) -> None:
    clock = [100.0]
    base = UnicycleBase(left_m=1.0, right_m=1.2, heading=0.5)
    emu = KobukiEmulator(base, clock=lambda: clock[0])
    fb = decode_feedback(emu.packet(clock[0])[3:-1])
    assert fb.core is not None
    assert fb.core.left_encoder != 0
    emu.power_cycle(1.0)
    assert not emu.powered
    clock[0] = 101.5
    fb = decode_feedback(emu.packet(clock[0])[3:-1])
    assert fb.core is not None
    assert fb.inertia is not None
    assert (fb.core.timestamp_ms, fb.core.left_encoder, fb.core.right_encoder) == (0, 0, 0)
    assert fb.inertia.angle_cdeg == 0
    assert emu.base_control == BaseControl(0, 0)  # it came back stopped


async def test_fault_hooks_undo_themselves(tmp_path: Path) -> None:
    lidar_port, base_port = PtyPort(tmp_path / "rplidar"), PtyPort(tmp_path / "kobuki")
    lidar, base = RplidarEmulator(RoomLidar()), KobukiEmulator(UnicycleBase())
    emus = Emulators([lidar_port], [base_port], [lidar], [base])
    emus.unplug(0, "base", 0.1)
    assert not base_port.present
    assert not (tmp_path / "kobuki").is_symlink()  # the device node went away
    noise = emus.line_noise(0, "lidar", 0.1, rate=1.0)
    assert lidar_port.corrupt_out is noise
    assert lidar_port.corrupt_in is noise
    emus.freeze(0, "lidar", 0.1)
    emus.power_cycle_base(0, 0.1)
    assert not base.powered
    await asyncio.sleep(0.3)
    assert base_port.present
    assert lidar_port.corrupt_out is None
    assert lidar_port.corrupt_in is None
    assert lidar._frozen.is_set()
    assert base.powered
    emus.unplug(0, "lidar", 10.0)
    await emus.stop()  # cancels what is pending
    assert not lidar_port.present
