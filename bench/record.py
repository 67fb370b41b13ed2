"""Recording cost at the daemon's rates: scan 5.5 Hz, odom 50 Hz, pose at scan rate, a
400 x 400 map every 5 s.

Prints (1) the writer thread's time per message of each kind (median of batches), and the
CPU share that implies at those rates; (2) a real-time run of the record plugin on an
event loop, measured side by side with the same traffic and no recorder, and with the
recorder flushing its chunk every ``record.flush_s`` (0.5 s, the default) and practically
never (10 s): process CPU seconds per wall second, the event loop's worst lag and the
file's growth; (3) what a SIGKILL loses: a real daemon recording traffic at those rates
(``tests/record/support.py``) is killed after a random 3-10 s, ``--kills`` times, and the
file it leaves is read back: kill time minus the delivery time of the last message
recovered (median and worst). The machine is shared and noisy: figures vary from run to run.

    .venv/bin/python bench/record.py [--seconds 20] [--kills 9]
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import datetime as dt
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd import messages as m
from robotd.bus import Bus
from robotd.config import RobotConfig, parse_config
from robotd.frames import Pose2D
from robotd.plugins import PluginContext, get_logger
from robotd.record.convert import epoch_offset
from robotd.record.plugin import RecordPlugin
from robotd.record.reader import read_messages
from robotd.record.recorder import Recorder
from robotd.record.sink import BusItem
from tests.record.support import kill_mid_recording

SCAN_HZ, ODOM_HZ, MAP_PERIOD_S = 5.5, 50.0, 5.0


def make_scan(i: int, rng: np.random.Generator) -> m.Scan:
    n = 360
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    ranges = 2.0 + np.sin(angles * 3) + rng.normal(0, 0.01, n)
    return m.Scan(
        i / SCAN_HZ, angles, ranges, ranges > 0.2, np.full(n, 40, np.uint8), 0.15, 12.0, 0.18
    )


def make_map(i: int) -> m.OccupancyGrid:
    data = np.full((400, 400), -1, np.int8)
    data[100:300, 100:300] = 0
    data[100:300, 100] = 100
    data[100, 100:300] = 100
    return m.OccupancyGrid(i * MAP_PERIOD_S, 0.05, Pose2D(-10, -10, 0), data, i)


def make_odom(k: int) -> m.Odometry:
    return m.Odometry(k / ODOM_HZ, Pose2D(0.001 * k, 0.0, 0.0005 * k), 0.1, 0.05)


def robot(directory: Path, flush_s: float = 0.5) -> RobotConfig:
    return parse_config(
        {
            "name": "bench",
            "state_dir": str(directory),
            "record": {"directory": "rec", "flush_s": flush_s},
        },
        environ={},
    )


def per_item(directory: Path) -> dict[str, float]:
    """Median seconds the writer spends on one message of each kind."""
    rng = np.random.default_rng(0)
    rec = Recorder(robot(directory), epoch_offset(), dt.datetime.now(dt.UTC), get_logger("record"))
    rec.open()
    kinds: dict[str, Callable[[int], Any]] = {
        "scan": lambda i: make_scan(i, rng),
        "odom": make_odom,
        "pose": lambda i: m.PoseStamped(i * 0.1, Pose2D(i * 0.01, 0, 0)),
        "map": make_map,
    }
    out = {}
    seq = 0
    for name, make in kinds.items():
        batch = 5 if name == "map" else 200
        samples = []
        for rep in range(7):
            msgs = [make(rep * batch + j) for j in range(batch)]
            t0 = time.perf_counter()
            for msg in msgs:
                seq += 1
                rec.handle(BusItem(seq, name, msg, time.monotonic()))
            samples.append((time.perf_counter() - t0) / batch)
        out[name] = statistics.median(samples)
    rec.close()
    return out


async def realtime(
    directory: Path, seconds: float, flush_s: float | None
) -> tuple[float, float, int]:
    """(CPU seconds per wall second, worst loop lag in s, bytes recorded) for paced
    daemon-rate traffic; no recorder if ``flush_s`` is None."""
    bus = Bus()
    r = robot(directory, flush_s or 0.5)
    threads = concurrent.futures.ThreadPoolExecutor(2)
    ctx = PluginContext("record", bus, r, get_logger("record"), threads, lambda: threads)
    task = None
    if flush_s is not None:
        plugin = RecordPlugin(r)
        task = asyncio.create_task(plugin.run(ctx))
        await plugin.subscribed.wait()
    rng = np.random.default_rng(1)
    scans = [make_scan(i, rng) for i in range(50)]
    maps = [make_map(i) for i in range(4)]
    loop = asyncio.get_running_loop()
    start, cpu0 = loop.time(), time.process_time()
    lag = 0.0
    k = 0
    while (now := loop.time()) - start < seconds:
        due = start + k / ODOM_HZ
        lag = max(lag, now - due)
        bus.publish(m.ODOM, make_odom(k))
        if k % round(ODOM_HZ / SCAN_HZ) == 0:
            i = k // round(ODOM_HZ / SCAN_HZ)
            bus.publish(m.SCAN, scans[i % len(scans)])
            bus.publish(m.POSE, m.PoseStamped(i / SCAN_HZ, Pose2D(0.01 * i, 0, 0)))
        if k % round(ODOM_HZ * MAP_PERIOD_S) == 0:
            bus.publish(m.MAP, maps[(k // 250) % len(maps)])
        k += 1
        await asyncio.sleep(max(0.0, start + k / ODOM_HZ - loop.time()))
    wall = loop.time() - start
    if task is not None:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    cpu = time.process_time() - cpu0
    threads.shutdown()
    size = sum(f.stat().st_size for f in (directory / "rec").glob("*.mcap"))
    return cpu / wall, lag, size


def kill_losses(kills: int, seed: int = 0) -> list[float]:
    """Seconds between SIGKILL and the delivery of the last message read back, per kill."""
    rng = random.Random(seed)
    losses = []
    for _ in range(kills):
        with tempfile.TemporaryDirectory() as tmp:
            killed = kill_mid_recording(Path(tmp), rng.randint(17, 55))
            stream = read_messages(killed.files)
            last = max((r.recv for r in stream), default=None)
            if last is None:
                print(f"  nothing recovered: {stream.damage()}")
                continue
            losses.append(killed.killed_at - last)
    return losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--kills", type=int, default=9)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        costs = per_item(Path(tmp) / "a")
        print("writer thread, median time per message (7 batches):")
        for name, t in costs.items():
            print(f"  {name:5s} {t * 1e3:8.3f} ms  ({1 / t:9.0f} msg/s)")
        rates = {"scan": SCAN_HZ, "odom": ODOM_HZ, "pose": SCAN_HZ, "map": 1 / MAP_PERIOD_S}
        share = sum(costs[n] * rates[n] for n in rates)
        print(f"implied writer CPU share at daemon rates: {100 * share:.2f} % of one core")
        print(f"real-time runs, {args.seconds:.0f} s each, same traffic:")
        base = None
        for label, flush_s in (("no recorder", None), ("flush 10 s", 10.0), ("flush 0.5 s", 0.5)):
            directory = Path(tmp) / label.replace(" ", "_")
            cpu, lag, size = asyncio.run(realtime(directory, args.seconds, flush_s))
            base = cpu if base is None else base
            rate = size / args.seconds
            print(
                f"  {label:12s} {100 * cpu:6.2f} % CPU (recorder {100 * (cpu - base):5.2f} %), "
                f"worst loop lag {lag * 1e3:6.1f} ms, file {rate / 1024:6.1f} KiB/s "
                f"({rate * 3600 / 2**20:5.0f} MiB/h)"
            )
    if args.kills:
        losses = kill_losses(args.kills)
        if losses:
            print(
                f"SIGKILL of a recording daemon, {len(losses)} kills: data lost (kill time - "
                f"last message read back) median {statistics.median(losses):.3f} s, "
                f"worst {max(losses):.3f} s"
            )
    print("(shared, noisy machine: compare the lines of one run, not across runs)")


if __name__ == "__main__":
    main()
