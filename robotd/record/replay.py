"""``robotd replay RUN.mcap [--slam] [--merge]``: a field run's scans and odometry, offline.

The recording's config builds the same SLAM (and merge) plugins the robot ran, on a bus of
their own; the recorded messages are published in the order the robot received them. The
feed is lock-step, so a replay does not depend on this machine's speed: after each scan it
waits for SLAM's ``slam_status`` for it (the SLAM plugin's contract: one per ``scan``
consumed, stamped with the scan's stamp, once the filter is done with it) before publishing
anything else, so no scan is coalesced away and every scan sees exactly the odometry
recorded before it.
With ``--merge``, each recorded peer state waits in the same way for the merge plugin's
result (one ``merge`` per ``peer_state``; one left unanswered within ``--timeout`` is
counted and the feed goes on). Without ``--slam``, merging gets the map recorded live.
``--seed`` replaces the SLAM seed; the same seed gives the same trajectory.

Outputs in ``--out``: ``trajectory.txt`` (``stamp x y theta`` per scan), the final map as
map_server ``map.pgm`` + ``map.yaml``, ``merges.jsonl`` and ``summary.json`` with the
difference to the trajectory recorded live (poses matched by stamp).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import concurrent.futures
import json
import math
import multiprocessing
import sys
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from robotd.bus import Bus, Mode, Subscription, Topic
from robotd.config import ConfigError, RobotConfig, load_config
from robotd.frames import Pose2D, wrap_angle
from robotd.messages import (
    CENTER,
    FRAMES,
    MAP,
    MERGE,
    ODOM,
    PEER_STATE,
    SCAN,
    SLAM_STATUS,
    MergeResult,
    OccupancyGrid,
    SlamStatus,
)
from robotd.plugins import Plugin, PluginContext, get_logger, load_plugin
from robotd.record.codec import to_jsonable

T = TypeVar("T")

# map_saver's thresholds (ROS map_server): occupied at >= 65, free at <= 25.
OCCUPIED_AT = 65
FREE_AT = 25


FIRST_ANSWER_FACTOR = 5

MERGE_INPUTS: dict[str, Topic[Any]] = {"center": CENTER, "frames": FRAMES}


class ReplayError(Exception):
    """The replay cannot go on (a plugin died, or never answered a scan)."""


class NoAnswer(ReplayError):
    """A plugin did not answer within the time allowed."""


class ReplayBus(Bus):
    """A bus that lets the replay await a plugin's subscribing before feeding it."""

    def __init__(self) -> None:
        super().__init__()
        self._subscribed: dict[str, asyncio.Event] = collections.defaultdict(asyncio.Event)

    def subscribe(
        self,
        topic: Topic[T],
        mode: Mode = "queue",
        maxsize: int = 64,
        *,
        name: str = "",
        replay_latest: bool = False,
    ) -> Subscription[T]:
        sub = super().subscribe(topic, mode, maxsize, name=name, replay_latest=replay_latest)
        if name != "replay":
            self._subscribed[topic.name].set()
        return sub

    async def subscribed(self, topic: Topic[Any]) -> None:
        await self._subscribed[topic.name].wait()


@dataclass
class ReplayResult:
    trajectory: list[tuple[float, Pose2D]] = field(default_factory=list)
    """(scan stamp, SLAM's answer for it)."""
    recorded_pose: list[tuple[float, Pose2D]] = field(default_factory=list)
    """The poses SLAM published live, (stamp, pose)."""
    recorded_status: list[tuple[float, Pose2D]] = field(default_factory=list)
    """SLAM's live answers per scan (``slam_status``), where the recording has them."""
    final_map: OccupancyGrid | None = None
    merges: list[MergeResult] = field(default_factory=list)
    scans: int = 0
    unanswered: int = 0
    """Peer states after which the merge plugin published nothing within the time allowed."""
    recovered: list[str] = field(default_factory=list)
    """What was recovered from files not closed (a daemon killed while recording)."""

    @property
    def recorded(self) -> list[tuple[float, Pose2D]]:
        """The live trajectory to compare with: SLAM's per-scan answers if recorded, else
        the poses it published."""
        return self.recorded_status or self.recorded_pose


@dataclass(frozen=True)
class TrajectoryDiff:
    matched: int
    max_translation: float
    rms_translation: float
    max_rotation: float


def compare(
    replayed: Iterable[tuple[float, Pose2D]], recorded: Iterable[tuple[float, Pose2D]]
) -> TrajectoryDiff:
    """Replayed against recorded poses that carry the same stamp (the scan's)."""
    by_stamp = dict(recorded)
    dt, dr = [], []
    for stamp, pose in replayed:
        ref = by_stamp.get(stamp)
        if ref is None:
            continue
        dt.append(math.hypot(pose.x - ref.x, pose.y - ref.y))
        dr.append(abs(wrap_angle(pose.theta - ref.theta)))
    if not dt:
        return TrajectoryDiff(0, math.nan, math.nan, math.nan)
    return TrajectoryDiff(len(dt), max(dt), math.sqrt(sum(d * d for d in dt) / len(dt)), max(dr))


def with_seed(robot: RobotConfig, seed: int | None, state_dir: Path) -> RobotConfig:
    """The recorded config, its SLAM seed replaced and its state kept in the output folder."""
    update: dict[str, Any] = {"state_dir": state_dir}
    if seed is not None:
        update["slam"] = robot.slam.model_copy(update={"seed": seed})
    return robot.model_copy(update=update)


async def _race(
    aw: Awaitable[T], plugins: list[asyncio.Task[None]], limit_s: float, what: str
) -> T:
    """Await ``aw`` unless a plugin dies first or ``limit_s`` seconds pass."""
    waiter = asyncio.ensure_future(aw)
    try:
        done, _ = await asyncio.wait(
            [waiter, *plugins], timeout=limit_s, return_when=asyncio.FIRST_COMPLETED
        )
    finally:
        if not waiter.done():
            waiter.cancel()
    if waiter in done:
        return waiter.result()
    for task in plugins:
        if task.done():
            exc = None if task.cancelled() else task.exception()
            raise ReplayError(f"plugin {task.get_name()} ended while {what}: {exc!r}") from exc
    raise NoAnswer(f"nothing after {limit_s:.0f} s while {what}")


async def _status_for(statuses: Subscription[SlamStatus], stamp: float) -> SlamStatus:
    """SLAM's answer to the scan stamped ``stamp`` (its ``slam_status``); answers stamped
    earlier belong to older scans and are skipped."""
    while True:
        status = await statuses.get()
        if status.stamp >= stamp:
            return status


def _started_process_pool() -> concurrent.futures.ProcessPoolExecutor:
    """A one-process pool whose worker is up (starting it takes a second or more, which
    belongs off the loop). Forkserver, as the daemon's: a fork of a process that holds the
    loop's and numba's threads can deadlock (Python >= 3.12 warns of it)."""
    pool = concurrent.futures.ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("forkserver")
    )
    pool.submit(int).result()
    return pool


async def replay(
    recording: Iterable[Any],
    robot: RobotConfig,
    slam: type[Plugin[Any]] | None,
    merge: type[Plugin[Any]] | None,
    *,
    answer_s: float = 60.0,
    progress: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Feed ``recording`` (``reader.Recorded`` items in bus order) through the plugins;
    ``answer_s`` bounds the wait for a plugin's answer (a pose per scan)."""
    bus = ReplayBus()
    result = ReplayResult()
    statuses = bus.subscribe(SLAM_STATUS, "queue", maxsize=1 << 20, name="replay")
    merges = bus.subscribe(MERGE, "queue", maxsize=1 << 20, name="replay")
    threads = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="replay")
    pools: list[concurrent.futures.ProcessPoolExecutor] = []
    if merge is not None:  # merging computes in a process: start it before the plugins
        pools.append(await asyncio.to_thread(_started_process_pool))

    def processes() -> concurrent.futures.Executor:
        if not pools:
            pools.append(_started_process_pool())
        return pools[0]

    plugins: list[asyncio.Task[None]] = []
    for cls in (c for c in (slam, merge) if c is not None):
        plugin = cls(robot)
        ctx = PluginContext(cls.name, bus, robot, get_logger(cls.name), threads, processes)
        plugins.append(asyncio.create_task(plugin.run(ctx), name=cls.name))
    try:
        # SCAN, not ODOM: a SLAM may read odometry with bus.latest instead of subscribing.
        needed: list[Topic[Any]] = [SCAN] if slam else []
        if merge:
            needed.append(PEER_STATE)
        for topic in needed:
            await _race(bus.subscribed(topic), plugins, answer_s, f"waiting for {topic.name}")
        last_scan = -math.inf
        for rec in recording:
            if rec.topic == "pose":
                result.recorded_pose.append((rec.msg.stamp, rec.msg.pose))
            elif rec.topic == "slam_status":
                result.recorded_status.append((rec.msg.stamp, rec.msg.pose))
            elif slam is not None and rec.topic == "odom":
                bus.publish(ODOM, rec.msg)
            elif slam is not None and rec.topic == "scan":
                bus.publish(SCAN, rec.msg)
                # the first answer may wait for kernels to compile (numba, cold cache)
                limit = answer_s * (FIRST_ANSWER_FACTOR if result.scans == 0 else 1)
                status = await _race(
                    _status_for(statuses, rec.msg.stamp), plugins, limit, f"on scan {rec.seq}"
                )
                result.trajectory.append((rec.msg.stamp, status.pose))
                last_scan = rec.msg.stamp
                result.scans += 1
                if progress is not None:
                    progress(result.scans)
            elif merge is not None and rec.topic == "peer_state":
                bus.publish(PEER_STATE, rec.msg)
                try:
                    answer = await _race(merges.get(), plugins, answer_s, f"merging {rec.seq}")
                    result.merges.append(answer)
                except NoAnswer:
                    result.unanswered += 1
            elif merge is not None and rec.topic in MERGE_INPUTS:
                bus.publish(MERGE_INPUTS[rec.topic], rec.msg)
            elif merge is not None and slam is None and rec.topic == "map":
                bus.publish(MAP, rec.msg)
        final = bus.latest(MAP)
        if slam is not None and (final is None or final.stamp < last_scan):
            maps = bus.subscribe(MAP, "latest", name="replay")
            try:
                final = await _race(
                    maps.get(), plugins, robot.slam.map_update_interval + 1.0, "awaiting the map"
                )
            except ReplayError:
                if any(t.done() for t in plugins):
                    raise
            finally:
                maps.close()
        result.final_map = final
        while (m := merges.get_nowait()) is not None:
            result.merges.append(m)
    finally:
        for task in plugins:
            task.cancel()
        await asyncio.gather(*plugins, return_exceptions=True)
        threads.shutdown(wait=False, cancel_futures=True)
        for pool in pools:
            pool.shutdown(wait=False, cancel_futures=True)
    return result


def write_map(grid: OccupancyGrid, stem: Path) -> None:
    """map_server's PGM + YAML (map_saver's trinary thresholds), top row = highest y."""
    data = grid.data.astype(np.int16)
    img = np.full(data.shape, 205, dtype=np.uint8)
    img[(data >= 0) & (data <= FREE_AT)] = 254
    img[data >= OCCUPIED_AT] = 0
    img = img[::-1]
    header = f"P5\n{grid.width} {grid.height}\n255\n".encode()
    stem.with_suffix(".pgm").write_bytes(header + img.tobytes())
    o = grid.origin
    stem.with_suffix(".yaml").write_text(
        f"image: {stem.with_suffix('.pgm').name}\nresolution: {grid.resolution!r}\n"
        f"origin: [{o.x!r}, {o.y!r}, {o.theta!r}]\nnegate: 0\n"
        f"occupied_thresh: {OCCUPIED_AT / 100}\nfree_thresh: {FREE_AT / 100}\n",
        encoding="utf-8",
    )


def write_outputs(result: ReplayResult, out: Path) -> TrajectoryDiff:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "trajectory.txt").open("w", encoding="utf-8") as f:
        for stamp, p in result.trajectory:
            f.write(" ".join(repr(float(v)) for v in (stamp, p.x, p.y, p.theta)) + "\n")
    if result.final_map is not None:
        write_map(result.final_map, out / "map")
    with (out / "merges.jsonl").open("w", encoding="utf-8") as f:
        for m in result.merges:
            f.write(json.dumps(to_jsonable(m)) + "\n")
    diff = compare(result.trajectory, result.recorded)
    summary = {
        "scans": result.scans,
        "recorded_poses": len(result.recorded),
        "matched_poses": diff.matched,
        "max_translation_m": diff.max_translation,
        "rms_translation_m": diff.rms_translation,
        "max_rotation_rad": diff.max_rotation,
        "merges": len(result.merges),
        "unanswered_peer_states": result.unanswered,
        "recovered_files": result.recovered,
        "map": None
        if result.final_map is None
        else {"width": result.final_map.width, "height": result.final_map.height},
    }
    (out / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2) + "\n")
    return diff


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recording", nargs="+", type=Path, help="RUN.mcap (every file of a rotated run)"
    )
    parser.add_argument("--slam", action="store_true", help="run SLAM on the recorded scans")
    parser.add_argument("--merge", action="store_true", help="run merging on the peers' maps")
    parser.add_argument("--out", type=Path, default=Path("replay-out"), help="output folder")
    parser.add_argument("--seed", type=int, default=None, help="SLAM seed (default: recorded)")
    parser.add_argument("--config", type=Path, help="a config to use instead of the recorded one")
    parser.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        help="seconds to wait for a plugin's answer (5 times this for the first scan)",
    )


class _Progress:
    def __init__(self, total: int) -> None:
        self.total = max(total, 1)
        self.tty = sys.stderr.isatty()
        self._shown = -1

    def __call__(self, done: int) -> None:
        pct = 100 * done // self.total
        if pct != self._shown and (self.tty or pct % 10 == 0):
            self._shown = pct
            end = "\r" if self.tty and done < self.total else "\n"
            print(f"replay: {done}/{self.total} scans ({pct}%)", end=end, file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    from robotd.record.reader import (
        RecordingError,
        count_messages,
        read_config,
        read_messages,
    )

    paths: list[Path] = args.recording
    if not (args.slam or args.merge):
        print("robotd replay: choose --slam and/or --merge", file=sys.stderr)
        return 2
    try:
        robot = load_config(args.config) if args.config else read_config(paths[0])
        slam = load_plugin("slam") if args.slam else None
        merge = load_plugin("merge") if args.merge else None
        robot = with_seed(robot, args.seed, args.out / "state")
        topics = {"scan", "odom", "pose", "slam_status", "map", "peer_state", "center", "frames"}
        progress = _Progress(count_messages(paths, "scan")) if slam else None
        recording = read_messages(paths, topics)
        result = asyncio.run(
            replay(
                recording,
                robot,
                slam,
                merge,
                answer_s=args.timeout,
                progress=progress,
            )
        )
    except (RecordingError, ReplayError) as exc:
        print(f"robotd replay: {exc}", file=sys.stderr)
        return 1
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 78
    result.recovered = recording.damage()
    for line in result.recovered:
        print(f"robotd replay: {line}", file=sys.stderr)
    diff = write_outputs(result, args.out)
    print(
        f"replayed {result.scans} scans, {len(result.merges)} merge results -> {args.out}\n"
        f"against the live run: {diff.matched} poses matched, max |dt| "
        f"{diff.max_translation:.6f} m, rms {diff.rms_translation:.6f} m, "
        f"max |dθ| {diff.max_rotation:.6f} rad"
    )
    return 0
