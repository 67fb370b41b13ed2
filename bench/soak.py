"""Soak: one robot's SLAM over a day of robot time, faster than real time.

A simulated robot (robotd.sim's world read through the drivers' codecs, tests/slam/support_world.py)
drives ``--laps`` circles of a room once; every scan, prepared as the SLAM plugin prepares
it (odometry pose, motion-compensated beams), is kept: that is the recording. The
recording is then looped, its stamps and odometry carried on from pass to pass (odometry
stays continuous, as on one long mission), into the filter with the benches' SLAM
settings (``BENCH_SLAM``, tests/slam/support_world.py). Every ``map_update_interval`` of
robot time comes what the plugin does at a map update: export the best particle's map and
encode its state for a restart.

At each checkpoint (robot hours, default 1 4 24) it prints the process's RSS, the tiles of
the particles' maps, and the median CPU milliseconds per filter update and per map update
over the hour before, the map update split into its parts (export the best map, snapshot
the state, encode it); at the end, each figure's ratio to its 1 h value (target: within
10 %). Those medians come from different hours of a shared machine; so the state kept at
each checkpoint is also encoded again at the end, the checkpoints taking turns, which
compares their costs side by side under one load. With ``--lock FILE`` it takes that flock
only for ``--segment-s`` of wall time at a time, so a long soak on a shared machine lets
others' runs through in between.

    .venv/bin/python bench/soak.py --particles 30 --hours 1 4 24
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from robotd.config import RobotConfig  # noqa: E402
from robotd.messages import Odometry  # noqa: E402
from robotd.slam.config import SlamConfig  # noqa: E402
from robotd.slam.frontend import PreparedScan, SavedSlam, SlamFrontEnd  # noqa: E402
from tests.slam.support_world import BENCH_SLAM, WorldRobots  # noqa: E402


def record(scene: str, laps: int, seed: int) -> list[PreparedScan]:
    """Every scan of ``laps`` circles, as the plugin would feed them to the filter."""
    world = WorldRobots(scene, 1, seed=seed, face_centre=False)
    front = SlamFrontEnd(RobotConfig(name="lyon"))
    scans: list[PreparedScan] = []
    for _, msg in world.events(3600.0 * 24):
        if isinstance(msg, Odometry):
            front.add_odometry(msg)
            continue
        prepared = front.prepare(msg)
        if prepared is not None:
            scans.append(prepared)
        if world.driver.laps(0) >= laps:
            return scans
    raise RuntimeError("the robot never completed its laps")


def looped(scans: list[PreparedScan]) -> Iterator[PreparedScan]:
    """The recording again and again: stamps and odometry go on from the pass before."""
    length = scans[-1].stamp - scans[0].stamp + (scans[1].stamp - scans[0].stamp)
    first = scans[0].odom.inverse()
    offset, base = 0.0, scans[0].odom
    while True:
        for s in scans:
            odom = base @ (first @ s.odom)
            yield PreparedScan(s.stamp + offset, odom, s.epoch, s.angles, s.ranges)
        offset += length
        base = odom


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class Segments:
    """Hold a flock for at most ``segment_s`` of wall time at a stretch (or no lock)."""

    def __init__(self, path: Path | None, segment_s: float) -> None:
        self.path, self.segment_s = path, segment_s
        self._fd: int | None = None
        self._since = 0.0
        self.waited_s = 0.0

    def tick(self) -> None:
        if self.path is None:
            return
        if self._fd is not None and time.monotonic() - self._since < self.segment_s:
            return
        self.release()
        t0 = time.monotonic()
        self._fd = os.open(self.path, os.O_RDONLY | os.O_CREAT, 0o644)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        self._since = time.monotonic()
        self.waited_s += self._since - t0

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def side_by_side(hours: list[float], kept: list[SavedSlam], repeats: int) -> None:
    """Each checkpoint's state encoded again, the checkpoints taking turns: the encode's
    cost and output by robot hour under one load (what the map is, not when it ran)."""
    times: list[list[float]] = [[] for _ in kept]
    sizes = [0] * len(kept)
    for _ in range(repeats):
        for k, saved in enumerate(kept):
            c0 = time.process_time()
            sizes[k] = len(saved.encode())
            times[k].append(1000.0 * (time.process_time() - c0))
    print(f"encode again, side by side ({repeats} turns, load {loadavg()}):")
    first = statistics.median(times[0])
    for h, saved, ts, size in zip(hours, kept, times, sizes, strict=False):
        grid = saved.grid
        raw_mb = (grid.counts.nbytes + grid.means.nbytes) / 1e6
        print(
            f"  {h:5.1f} h: {statistics.median(ts):6.1f} ms ({statistics.median(ts) / first:.3f}"
            f" of {hours[0]:g} h), {size / 1e6:.2f} MB out of {raw_mb:.2f} MB, counts max"
            f" {int(grid.counts.max())}"
        )  # fmt: skip


def loadavg() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="chair_and_box")
    parser.add_argument("--laps", type=int, default=3, help="circles recorded, then looped")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--particles", type=int, default=30)
    parser.add_argument("--hours", type=float, nargs="+", default=[1.0, 4.0, 24.0])
    parser.add_argument("--lock", type=Path, default=None, help="e.g. /work/locks/cpu")
    parser.add_argument("--segment-s", type=float, default=120.0)
    parser.add_argument("--repeats", type=int, default=20, help="turns of the side-by-side encode")
    args = parser.parse_args()
    hours = sorted(args.hours)
    cfg = SlamConfig(**BENCH_SLAM, particles=args.particles, seed=args.seed)
    t0 = time.perf_counter()
    scans = record(args.scene, args.laps, args.seed)
    lap_s = (scans[-1].stamp - scans[0].stamp) / args.laps
    print(f"# soak: scene {args.scene}, {args.laps} laps recorded ({len(scans)} scans, "
          f"{lap_s:.0f} s a lap) in {time.perf_counter() - t0:.0f} s, looped; {cfg.particles}"
          f" particles, linearUpdate {cfg.linearUpdate}, angularUpdate {cfg.angularUpdate},"
          f" map update every {cfg.map_update_interval} s of robot time")  # fmt: skip
    print(f"# {os.cpu_count()} CPUs shared; figures are CPU time (time.process_time)")
    front = SlamFrontEnd(RobotConfig(name="lyon", slam=cfg))
    lock = Segments(args.lock, args.segment_s)
    update_ms: list[float] = []
    map_ms: list[float] = []
    parts_ms: dict[str, list[float]] = {"export": [], "snapshot": [], "encode": []}
    kept: list[SavedSlam] = []
    saved: SavedSlam | None = None
    rows: list[tuple[float, float, int, int, float, float]] = []
    start = scans[0].stamp
    next_map = start + cfg.map_update_interval
    wall0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stack.callback(lock.release)
        for scan in looped(scans):
            lock.tick()
            c0 = time.process_time()
            info = front.step(scan)
            if info.processed:
                update_ms.append(1000.0 * (time.process_time() - c0))
            if scan.stamp >= next_map:
                next_map += cfg.map_update_interval
                c0 = time.process_time()
                front.grid_map()
                c1 = time.process_time()
                saved = front.saved()
                assert saved is not None
                c2 = time.process_time()
                saved.encode()
                c3 = time.process_time()
                map_ms.append(1000.0 * (c3 - c0))
                for part, ms in zip(parts_ms, (c1 - c0, c2 - c1, c3 - c2), strict=True):
                    parts_ms[part].append(1000.0 * ms)
            robot_h = (scan.stamp - start) / 3600.0
            if robot_h >= hours[len(rows)]:
                rows.append(
                    (
                        hours[len(rows)],
                        rss_mb(),
                        front.filter.grids.tiles_in_use,
                        front.filter.processed,
                        statistics.median(update_ms),
                        statistics.median(map_ms),
                    )
                )
                h, rss, tiles, updates, ums, mms = rows[-1]
                parts = ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in parts_ms.items())
                print(
                    f"robot {h:5.1f} h: RSS {rss:7.1f} MB, tiles {tiles:6d}, updates {updates:7d},"
                    f" {ums:6.1f} ms/update, {mms:6.1f} ms/map update ({parts}; medians since"
                    f" the last checkpoint), wall {time.perf_counter() - wall0:6.0f} s, load"
                    f" {loadavg()}",
                    flush=True,
                )  # fmt: skip
                if saved is not None:
                    kept.append(saved)
                update_ms.clear()
                map_ms.clear()
                for v in parts_ms.values():
                    v.clear()
                if len(rows) == len(hours):
                    break
    first = rows[0]
    print()
    print(f"ratios to the {first[0]:g} h values (target: within 10 %):")
    for h, rss, tiles, _, ums, mms in rows[1:]:
        print(
            f"  {h:5.1f} h: RSS {rss / first[1]:.3f}, tiles {tiles / first[2]:.3f}, ms/update"
            f" {ums / first[4]:.3f}, ms/map update {mms / first[5]:.3f}"
        )
    side_by_side(hours, kept, args.repeats)
    if args.lock is not None:
        print(f"(waited {lock.waited_s:.0f} s for the lock between segments)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
