"""Driver benchmarks: decode throughput against the wire rates, CPU share at wire rate, the
odom frame across an unplugged base and a restarted driver, and ``robotd base stop``.

    .venv/bin/python bench/drivers.py [--seconds 4] [--repeats 3]

Prints figures, asserts nothing. The machine is shared (2 cores, several engineers):
throughput is the median of repeats, and each CPU share is measured side by side in one
run (emulator alone, then emulator + driver, same process, same duration), so load from
others shifts both similarly; still, read the figures as rough.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import math
import multiprocessing
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robotd.bus import Bus
from robotd.config import parse_config
from robotd.drivers.kobuki.motion import (
    DiffDriveOdometry,
)
from robotd.drivers.kobuki.plugin import (
    KobukiPlugin,
)
from robotd.drivers.kobuki.protocol import (
    BaseControl,
    CoreSensors,
    FeedbackPacket,
    Inertia,
    PacketFinder,
    decode_feedback,
    encode_packet,
)
from robotd.drivers.rplidar.plugin import (
    RplidarPlugin,
)
from robotd.drivers.rplidar.protocol import (
    Capsule,
    CapsuleDecoder,
    SampleDecoder,
    encode_samples,
    frame_offsets_reference,
)
from robotd.drivers.rplidar.revolutions import (
    RevolutionAssembler,
    revolution_to_scan,
)
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import BUMPER, DEVICE, ODOM, SCAN, DeviceStatus, Odometry
from robotd.plugins import PluginContext, get_logger
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.pty import PtyPort
from robotd.sim.rplidar_emu import RplidarEmulator
from robotd.sim.scripted import RoomLidar, UnicycleBase
from robotd.sim.sources import BaseFeedback

LIDAR_WIRE_SAMPLES_S = 360 * 5.5  # A1 standard SCAN, protocols.md §1.8
KOBUKI_WIRE_PACKETS_S = 50.0


def _median_rate(fn: Callable[[], int], repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def lidar_stream(revolutions: int) -> bytes:
    room = RoomLidar()
    rev = room.revolution(0.0)
    start = np.zeros(rev.angles_deg.shape[0], dtype=np.bool_)
    start[0] = True
    one = encode_samples(start, rev.quality, rev.angles_deg, rev.distances_mm)
    return one * revolutions


def bench_lidar_decode(repeats: int) -> None:
    data = lidar_stream(100)
    n_samples = len(data) // 5

    def decode(chunk: int) -> Callable[[], int]:
        def run() -> int:
            dec = SampleDecoder()
            for i in range(0, len(data), chunk):
                dec.feed(data[i : i + chunk])
            return dec.samples

        return run

    def pipeline() -> int:
        dec, asm = SampleDecoder(), RevolutionAssembler()
        for i in range(0, len(data), 100):
            for rev in asm.feed(dec.feed(data[i : i + 100]), float(i)):
                revolution_to_scan(rev, 0.0, 0.15, 12.0)
        return dec.samples

    capsules = b"".join(
        Capsule(
            round(a * 64) % 23040, False, np.full(32, 1500, np.int64), np.zeros(32, np.int64)
        ).encode()
        for a in np.arange(0, 360 * 100, 32) % 360
    )

    def express() -> int:
        dec = CapsuleDecoder()
        for i in range(0, len(capsules), 168):
            dec.feed(capsules[i : i + 168])
        return dec.samples

    def reference() -> int:
        return len(frame_offsets_reference(data[: len(data) // 10])[0])

    print(
        f"RPLidar SCAN decode (samples/s; wire rate of an A1: {LIDAR_WIRE_SAMPLES_S:.0f} samples/s)"
    )
    for label, fn in (
        ("numpy decoder, 100-byte reads (~10 ms of wire)", decode(100)),
        ("numpy decoder, 4096-byte reads", decode(4096)),
        ("decode + revolutions + Scan, 100-byte reads", pipeline),
        ("EXPRESS_SCAN capsules, 2-capsule reads", express),
        ("byte-wise reference rule, offsets only (pure Python)", reference),
    ):
        rate = _median_rate(fn, repeats)
        print(f"  {label:50s} {rate:12,.0f}  ({rate / LIDAR_WIRE_SAMPLES_S:8,.0f}x wire)")
    print(f"  ({n_samples} samples per run, median of {repeats})")


def kobuki_stream(packets: int) -> bytes:
    out = []
    for i in range(packets):
        core = CoreSensors(20 * i, 0, 0, 0, 7 * i, 9 * i, battery_dv=162)
        out.append(encode_packet(FeedbackPacket(core, Inertia(i % 18000, 5)).encode()))
    return b"".join(out)


def kobuki_emulator_stream(packets: int) -> bytes:
    """What the emulator sends: with the optional sub-payloads of a real base."""
    emu = KobukiEmulator(UnicycleBase(left_m_s=0.2, right_m_s=0.25))
    return b"".join(emu.packet(0.02 * i) for i in range(packets))


def bench_kobuki_decode(repeats: int) -> None:
    n = 5000
    print(f"Kobuki feedback (packets/s; wire rate {KOBUKI_WIRE_PACKETS_S:.0f} packets/s)")
    for label, data in (
        ("frame + sub-payloads + odometry, 30-byte reads", kobuki_stream(n)),
        ("the same, packets with 0x03/05/06/0D/10 as well", kobuki_emulator_stream(n)),
    ):

        def run(data: bytes = data) -> int:
            finder, odo = PacketFinder(), DiffDriveOdometry()
            for i in range(0, len(data), 30):
                for payload in finder.feed(data[i : i + 30]):
                    fb = decode_feedback(payload)
                    if fb.core is not None:
                        odo.update(fb.core, fb.inertia)
            return finder.packets

        rate = _median_rate(run, repeats)
        print(f"  {label:50s} {rate:12,.0f}  ({rate / KOBUKI_WIRE_PACKETS_S:8,.0f}x wire)")
    print(f"  ({n} packets per run, median of {repeats})")


def bench_resync_cost() -> None:
    """Samples lost to one garbage burst under the SDK rule, on realistic streams."""
    rng = random.Random(7)
    lost = []
    for _ in range(500):
        room = RoomLidar(x=rng.uniform(0.3, 4.7), y=rng.uniform(0.3, 3.7), yaw=rng.uniform(-3, 3))
        rev = room.revolution(0.0)
        order = np.roll(np.arange(360), -rng.randrange(360))
        good = encode_samples(
            order == 0, rev.quality[order], rev.angles_deg[order], rev.distances_mm[order]
        )
        ref = SampleDecoder().feed(good)
        want = list(zip(ref.angle_deg, ref.distance_mm, strict=True))
        out = SampleDecoder().feed(rng.randbytes(rng.randint(1, 64)) + good)
        got = list(zip(out.angle_deg, out.distance_mm, strict=True))
        lost.append(next(k for k in range(361) if got[len(got) - (360 - k) :] == want[k:]))
    arr = np.array(lost)
    print(
        "RPLidar resync cost of one garbage burst (samples, 500 random rooms): "
        f"median {np.median(arr):.0f}, p95 {np.percentile(arr, 95):.0f}, max {arr.max()}"
    )


# --------------------------------------------------------------------------- CPU share


def _emulator_process(device: str, link: str, ready: Any, stop: Any, result: Any) -> None:
    """Child process: one emulator on a pty at ``link`` until ``stop``; reports its CPU."""

    async def serve() -> None:
        port = PtyPort(link)
        emu: RplidarEmulator | KobukiEmulator
        emu = RplidarEmulator(RoomLidar()) if device == "lidar" else KobukiEmulator(UnicycleBase())
        task = asyncio.create_task(emu.serve(port), name="bench-emulator")
        ready.set()
        c0, t0 = time.process_time(), time.perf_counter()
        await asyncio.to_thread(stop.wait)
        result.put((time.process_time() - c0) / (time.perf_counter() - t0))
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        port.close()

    asyncio.run(serve())


async def _driver_share(device: str, tmp: str, seconds: float) -> tuple[float, float, float, float]:
    """(driver user and system CPU shares, emulator CPU share, rate), the emulator running
    in another process."""
    ctx_mp = multiprocessing.get_context("spawn")
    ready, stop, result = ctx_mp.Event(), ctx_mp.Event(), ctx_mp.Queue()
    link = str(Path(tmp) / device)
    child = ctx_mp.Process(target=_emulator_process, args=(device, link, ready, stop, result))
    child.start()
    await asyncio.to_thread(ready.wait, 30.0)
    robot = parse_config(
        {"name": "bench", "state_dir": tmp, "devices": {device: {"port": link}}}, environ={}
    )
    bus = Bus()
    pool = concurrent.futures.ThreadPoolExecutor(1)
    plugin: RplidarPlugin | KobukiPlugin
    if device == "lidar":
        plugin = RplidarPlugin(robot)
        sub: Any = bus.subscribe(SCAN, mode="latest")
    else:
        plugin = KobukiPlugin(robot)
        sub = bus.subscribe(ODOM, mode="latest")
        bus.subscribe(BUMPER, mode="latest")
    ctx = PluginContext("bench", bus, robot, get_logger("bench"), pool, lambda: pool)
    task = asyncio.create_task(plugin.run(ctx), name="bench-driver")
    await asyncio.sleep(1.0)  # connect and settle before measuring
    n0 = plugin.stats.samples if isinstance(plugin, RplidarPlugin) else sub.received
    c0, t0 = os.times(), time.perf_counter()
    await asyncio.sleep(seconds)
    c1, wall = os.times(), time.perf_counter() - t0
    user, system = c1.user - c0.user, c1.system - c0.system
    n1 = plugin.stats.samples if isinstance(plugin, RplidarPlugin) else sub.received
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    stop.set()
    emu_share = await asyncio.to_thread(result.get, True, 30.0)
    await asyncio.to_thread(child.join, 30.0)
    pool.shutdown()
    return user / wall, system / wall, float(emu_share), (n1 - n0) / wall


async def _idle_share(seconds: float) -> float:
    c0, t0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(seconds)
    return (time.process_time() - c0) / (time.perf_counter() - t0)


async def _wakeup_floor(rate_hz: float, seconds: float) -> float:
    """CPU share of an event loop that only wakes up ``rate_hz`` times a second on a pipe
    (the writer thread included): what any driver pays before decoding a byte."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    loop = asyncio.get_running_loop()
    ready = asyncio.Event()
    received = 0

    def on_readable() -> None:
        nonlocal received
        received += len(os.read(r, 4096))
        ready.set()

    def writer(count: int) -> None:
        t = time.perf_counter()
        for _ in range(count):
            t += 1.0 / rate_hz
            time.sleep(max(0.0, t - time.perf_counter()))
            os.write(w, bytes(100))

    loop.add_reader(r, on_readable)
    count = int(rate_hz * seconds)
    thread = asyncio.create_task(asyncio.to_thread(writer, count), name="bench-writer")
    c0, t0 = time.process_time(), time.perf_counter()
    # Count bytes, not wake-ups: under load two writes can arrive as one read.
    while received < 100 * count:
        await ready.wait()
        ready.clear()
    share = (time.process_time() - c0) / (time.perf_counter() - t0)
    await thread
    loop.remove_reader(r)
    os.close(r)
    os.close(w)
    return share


async def bench_cpu(seconds: float, repeats: int) -> None:
    print(
        f"CPU share at wire rate (% of one core, median of {repeats} × {seconds:.0f} s; "
        "driver and emulator in separate processes)"
    )
    idle = statistics.median([await _idle_share(min(seconds, 1.0)) for _ in range(repeats)])
    print(f"  {'idle event loop (baseline)':30s} {100 * idle:6.2f} %")
    for hz in (100.0, 50.0):
        floor = statistics.median([await _wakeup_floor(hz, 2.0) for _ in range(repeats)])
        print(f"  {f'bare loop woken {hz:.0f}×/s by a pipe':30s} {100 * floor:6.2f} %")
    with tempfile.TemporaryDirectory() as tmp:
        for device, name, unit in (
            ("lidar", "RPLidar driver (A1, 5.5 Hz)", "samples/s"),
            ("base", "Kobuki driver (50 Hz)", "Odometry/s"),
        ):
            runs = [await _driver_share(device, tmp, seconds) for _ in range(repeats)]
            user = statistics.median(r[0] for r in runs)
            system = statistics.median(r[1] for r in runs)
            emu = statistics.median(r[2] for r in runs)
            rate = statistics.median(r[3] for r in runs)
            print(
                f"  {name:30s} {100 * (user + system):6.2f} %  (user {100 * user:.2f} %, "
                f"system {100 * system:.2f} %; its emulator {100 * emu:.2f} %; {rate:,.0f} {unit})"
            )


# --------------------------------------------------------------------------- odom frame


class ArcBase(UnicycleBase):
    """A base pushed along a circle at fixed wheel speeds whatever it is told, whose true
    pose is known at any time: it drives on while unobserved (unplugged, no driver)."""

    def __init__(self, left_m_s: float = 0.10, right_m_s: float = 0.14) -> None:
        super().__init__(left_m_s=left_m_s, right_m_s=right_m_s)
        self.t0: float | None = None

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self._advance(t)

    def feedback(self, t: float) -> BaseFeedback:
        if self.t0 is None:
            self.t0 = t
        return super().feedback(t)

    def pose_at(self, t: float) -> tuple[float, float, float]:
        assert self.t0 is not None
        v, w = 0.5 * (self.left_m_s + self.right_m_s), self.rate
        th = w * (t - self.t0)
        return v / w * math.sin(th), v / w * (1.0 - math.cos(th)), th


async def _odom_error_after(gap: str, seconds: float, tmp: str) -> tuple[float, float, bool]:
    """(position error m, heading error rad, same epoch) of the odometry against the truth
    once the driver is back after ``gap``: "unplug" (the base's USB out for ``seconds``) or
    "restart" (the driver stopped and a new one started on its saved state)."""
    port = PtyPort(Path(tmp) / f"kobuki-{gap}")
    base = ArcBase()
    emu = KobukiEmulator(base)
    state = Path(tmp) / f"state-{gap}"
    robot = parse_config(
        {"name": "bench", "state_dir": str(state), "devices": {"base": {"port": port.path}}},
        environ={},
    )
    bus = Bus()
    pool = concurrent.futures.ThreadPoolExecutor(1)
    ctx = PluginContext("bench", bus, robot, get_logger("bench"), pool, lambda: pool)
    odom = bus.subscribe(ODOM, mode="latest")
    devices = bus.subscribe(DEVICE)

    async def device(up: bool) -> DeviceStatus:
        while (ev := await devices.get()).up != up:
            pass
        return ev

    serve = asyncio.create_task(emu.serve(port), name="bench-kobuki-emu")
    driver = asyncio.create_task(KobukiPlugin(robot).run(ctx), name="bench-kobuki")
    try:
        await device(True)
        before: Odometry = await odom.get()
        if gap == "unplug":
            port.vanish()
            await asyncio.sleep(seconds)
            port.reappear()
        else:
            driver.cancel()
            await asyncio.gather(driver, return_exceptions=True)
            await asyncio.sleep(seconds)
            driver = asyncio.create_task(KobukiPlugin(robot).run(ctx), name="bench-kobuki")
        await device(True)
        for _ in range(10):
            after: Odometry = await odom.get()
    finally:
        for task in (driver, serve):
            task.cancel()
        await asyncio.gather(driver, serve, return_exceptions=True)
        port.close()
        pool.shutdown()
    # The odom frame starts wherever the base was at the driver's first packet: compare
    # the motion between the two readings, odometry against truth.
    moved = before.pose.inverse() @ after.pose
    truth = Pose2D(*base.pose_at(before.stamp)).inverse() @ Pose2D(*base.pose_at(after.stamp))
    return (
        math.hypot(moved.x - truth.x, moved.y - truth.y),
        abs(wrap_angle(moved.theta - truth.theta)),
        after.epoch == before.epoch,
    )


async def bench_odom_frame(repeats: int) -> None:
    print(
        "Odometry against the truth once the base is back (base on an arc at 0.12 m/s, "
        f"0.17 rad/s, gone for 1 s; median of {repeats})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for gap, label in (
            ("unplug", "base unplugged, replugged"),
            ("restart", "driver restarted"),
        ):
            runs = [await _odom_error_after(gap, 1.0, tmp) for _ in range(repeats)]
            pos = statistics.median(r[0] for r in runs)
            head = statistics.median(r[1] for r in runs)
            kept = sum(r[2] for r in runs)
            print(
                f"  {label:30s} position {1000 * pos:6.1f} mm, heading "
                f"{math.degrees(head):5.2f}°, same odom frame {kept}/{repeats}"
            )


# --------------------------------------------------------------------------- base stop


async def _base_stop_once(link: str, emu: KobukiEmulator) -> tuple[float, float]:
    """(seconds until the first stop frame reached the base, seconds until the command
    exited) for one ``robotd base stop --port``, from the moment it is spawned."""
    emu.base_control = BaseControl(200, 0)
    before = emu.base_controls
    t0 = time.perf_counter()
    proc = await asyncio.create_subprocess_exec(
        str(Path(sys.executable).with_name("robotd")),
        "base",
        "stop",
        "--port",
        link,
        stdout=asyncio.subprocess.DEVNULL,
    )
    await emu.changes.wait_until(lambda: emu.base_controls > before)
    first = time.perf_counter() - t0
    await proc.wait()
    return first, time.perf_counter() - t0


def _python_s(code: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - t0


async def bench_base_stop(repeats: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        port = PtyPort(Path(tmp) / "kobuki")
        emu = KobukiEmulator(UnicycleBase())
        serve = asyncio.create_task(emu.serve(port), name="bench-stop-emu")
        runs = [await _base_stop_once(port.path, emu) for _ in range(max(repeats, 5))]
        serve.cancel()
        await asyncio.gather(serve, return_exceptions=True)
        port.close()
    n = max(repeats, 5)
    bare = statistics.median(_python_s("pass") for _ in range(n))
    light = "import robotd.cli, robotd.drivers.kobuki.stop, serial, yaml"
    imports = statistics.median(_python_s(light) for _ in range(n)) - bare
    first = statistics.median(r[0] for r in runs)
    done = statistics.median(r[1] for r in runs)
    print(f"robotd base stop --port (median of {len(runs)}; it sends stops for 0.3 s)")
    print(f"  {'first stop frame at the base':40s} {1000 * first:6.0f} ms")
    print(f"  {'exited':40s} {1000 * done:6.0f} ms")
    print(f"  {'its imports (cli, stop, pyserial, PyYAML)':40s} {1000 * imports:6.0f} ms")
    print(f"  {'python startup alone':40s} {1000 * bare:6.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print("(shared 2-core machine: figures are indicative, not a controlled measurement)")
    bench_lidar_decode(args.repeats)
    bench_kobuki_decode(args.repeats)
    bench_resync_cost()
    asyncio.run(bench_cpu(args.seconds, args.repeats))
    asyncio.run(bench_odom_frame(args.repeats))
    asyncio.run(bench_base_stop(args.repeats))


if __name__ == "__main__":
    main()
