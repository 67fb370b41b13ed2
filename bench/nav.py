"""Navigation bench: the real nav and safety plugins in a closed loop, noise on.

    .venv/bin/python bench/nav.py [--circle-s 20] [--presses 20] [--blind 10] [--sim-goals 20]
    .venv/bin/python bench/nav.py --sim RUN_DIR...    # score `robotd sim` runs from their truth

What runs where (say so next to the figures):

* the base (``--base``, both satisfy :class:`BaseLink`): ``kinematic`` (default), a 50 Hz
  stand-in for driver + emulator that integrates a noisy unicycle (wheel slip) at every
  20 ms "feedback packet", publishes BUMPER and ODOM and drives with the latest BASE_CMD;
  ``emulated``, the byte-exact Kobuki emulator on a pty driven by the real Kobuki driver
  plugin, the same unicycle behind it as its BaseSource (needs the drivers branch merged).
* the pose: FRAMES at 10 Hz from the true pose plus noise (5 mm, 0.3°), standing in for
  SLAM + the centre broadcaster; a clear SCAN at 10 Hz feeds the lidar guard.
* the load, in a worker thread of the same process: first a numba ``nogil`` kernel run
  back to back (SLAM's scan matching is such a kernel) with numpy glue between calls, then,
  as the worst case, pure-Python loops that hold the GIL.

Figures: radial RMS error on a 1.5 m circle (truth sampled at 50 Hz, steady state), the
control period (stamps of the nav plugin's CMD_VEL) without and with the load, side by
side; θ goals on the bus and in simulated time; bumper press -> stop command latency,
from the packet that reports the press to the base's receipt of the safety stop.
The machine is shared (2 cores, several engineers): periods and latencies are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import itertools
import logging
import math
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import structlog
from numba import njit

from robotd.aio import cancel_and_wait
from robotd.bus import Bus, Subscription
from robotd.config import RobotConfig, parse_config
from robotd.frames import (
    BASE_LINK,
    CENTER,
    DEPART,
    MAP,
    FrameTree,
    Pose2D,
    depart_pose,
    wrap_angle,
)
from robotd.messages import (
    BASE_CMD,
    BUMPER,
    CMD_VEL,
    FRAMES,
    NAV_GOAL,
    NAV_STATUS,
    ODOM,
    POSE,
    SCAN,
    Bumper,
    BumperBits,
    Frames,
    MissionStatus,
    NavGoal,
    NavState,
    NavStatus,
    Odometry,
    PoseStamped,
    Scan,
    VelocityCommand,
    VelocitySource,
)
from robotd.nav import controller as C
from robotd.nav.plugin import NavPlugin
from robotd.nav.safety.plugin import SafetyPlugin
from robotd.plugins import PluginContext, get_logger
from robotd.record.reader import RecordingError, read_messages
from robotd.sim.sources import BaseFeedback
from robotd.sim.truth import read_truth
from robotd.sim.unicycle import Unicycle, UnicycleNoise

RADIUS = 1.5
CENTER_IN_MAP = Pose2D(0.8, -0.4, 0.0)
PACKET_S = 0.02
SCAN_S = 0.1


@dataclass
class Recorder:
    """Truth samples at every feedback packet, and press -> stop latencies."""

    samples: list[tuple[float, Pose2D]] = field(default_factory=list)
    press_times: list[float] = field(default_factory=list)
    stop_latencies: list[float] = field(default_factory=list)
    _reported_at: float | None = None
    _bits: int = 0

    def packet(self, t: float, pose: Pose2D, bits: int) -> None:
        """A feedback packet left the base at ``t``, reporting ``bits``."""
        self.samples.append((t, pose))
        if bits and not self._bits:
            self._reported_at = t
            self.press_times.append(t)
        self._bits = bits

    def stop_received(self, t: float, stamp: float | None = None) -> None:
        """The base received a stop at ``t`` (``stamp``: when it was made, if known)."""
        since = self._reported_at
        if since is not None and (stamp is None or stamp >= since):
            self.stop_latencies.append(t - since)
            self._reported_at = None


class BaseLink(Protocol):
    """What the bench needs of a base: the world it moves, a press, its run loop, and a
    recorder of truth and latencies."""

    world: Unicycle
    rec: Recorder

    def press(self, bits: BumperBits) -> None: ...

    async def run(self, ctx: PluginContext) -> None: ...


@dataclass
class KinematicBase:
    """A 50 Hz base without serial bytes: feedback packets out (BUMPER, ODOM), the latest
    BASE_CMD in. Latency: to the base task's receipt of the safety stop."""

    world: Unicycle
    rec: Recorder = field(default_factory=Recorder)

    def press(self, bits: BumperBits) -> None:
        """Press (bits != 0) or release: reported by the next feedback packet."""
        self.world.bumper = int(bits)

    async def run(self, ctx: PluginContext) -> None:
        bus = ctx.bus
        commands = bus.subscribe(BASE_CMD, "queue", maxsize=256, name="bench.base")
        loop = asyncio.get_running_loop()
        self.world.t = time.monotonic()
        reader = asyncio.create_task(self._commands(commands), name="bench.base.cmd")
        deadline = loop.time()
        try:
            while True:
                now = time.monotonic()
                self.world.advance(now)
                bits = self.world.bumper
                self.rec.packet(now, self.world.pose, bits)
                bus.publish(BUMPER, Bumper(now, bumper=BumperBits(bits)))
                bus.publish(ODOM, Odometry(now, self.world.pose, 0.0, 0.0))
                deadline += PACKET_S
                await asyncio.sleep(max(0.0, deadline - loop.time()))
        finally:
            await cancel_and_wait(reader)
            commands.close()

    async def _commands(self, commands: Subscription[VelocityCommand]) -> None:
        while True:
            cmd = await commands.get()
            received = time.monotonic()
            if cmd.source is VelocitySource.SAFETY and cmd.v == 0.0 and cmd.omega == 0.0:
                self.rec.stop_received(received, cmd.stamp)
            self.world.advance(received)
            self.world.drive(cmd.v, cmd.omega)


class _Witness:
    """The world as the Kobuki emulator's BaseSource, recording what crosses the wire."""

    def __init__(self, world: Unicycle, rec: Recorder) -> None:
        self.world, self.rec = world, rec

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self.world.command(t, left_mm_s, right_mm_s)
        if left_mm_s == 0.0 and right_mm_s == 0.0:
            self.rec.stop_received(t)

    def feedback(self, t: float) -> BaseFeedback:
        fb = self.world.feedback(t)
        self.rec.packet(t, self.world.pose, fb.bumper)
        return fb


@dataclass
class EmulatedKobukiBase:
    """The Kobuki emulator (robotd/sim/kobuki_emu.py) on a pty, driven by the real Kobuki
    driver plugin, with the world behind it. Needs the drivers branch. Latency: from the
    feedback packet carrying the press to the emulator decoding the stop off the wire."""

    world: Unicycle
    directory: Path
    rec: Recorder = field(default_factory=Recorder)

    def press(self, bits: BumperBits) -> None:
        self.world.bumper = int(bits)

    async def run(self, ctx: PluginContext) -> None:
        from robotd.drivers.kobuki.plugin import KobukiPlugin
        from robotd.sim.kobuki_emu import KobukiEmulator
        from robotd.sim.pty import PtyPort

        port = PtyPort(self.directory / "kobuki")
        robot = ctx.robot
        devices = robot.devices.model_copy(
            update={"base": robot.devices.base.model_copy(update={"port": port.path})}
        )
        robot = robot.model_copy(update={"devices": devices})
        driver_ctx = PluginContext(
            "kobuki", ctx.bus, robot, get_logger("kobuki"), ctx.threads, ctx.processes
        )
        self.world.t = time.monotonic()
        emu = KobukiEmulator(_Witness(self.world, self.rec))
        tasks = [
            asyncio.create_task(emu.serve(port), name="bench.kobuki-emu"),
            asyncio.create_task(KobukiPlugin(robot).run(driver_ctx), name="bench.kobuki"),
        ]
        try:
            await asyncio.gather(*tasks)
        finally:
            await cancel_and_wait(*reversed(tasks))
            port.close()


def frames_for(base_in_map: Pose2D, depart: Pose2D, stamp: float) -> Frames:
    tree = (
        FrameTree()
        .with_edge(MAP, CENTER, CENTER_IN_MAP)
        .with_edge(CENTER, DEPART, depart)
        .with_edge(MAP, BASE_LINK, base_in_map)
    )
    return Frames(stamp, tree)


def clear_scan(stamp: float) -> Scan:
    """One clear revolution that began at ``stamp`` and took SCAN_S."""
    n = 360
    return Scan(
        stamp,
        np.linspace(-math.pi, math.pi, n, endpoint=False),
        np.full(n, 3.0),
        np.ones(n, bool),
        np.full(n, 40, np.uint8),
        0.15,
        12.0,
        SCAN_S,
    )


@dataclass
class Senses:
    """SLAM + centre broadcaster + lidar stand-in: noisy POSE and FRAMES, and a clear SCAN
    (stamped at the revolution's start, as the driver does) at 10 Hz; ``blind`` stops all
    three, as an unplugged lidar does (SLAM's pose comes with the scans)."""

    bus: Bus
    world: Unicycle
    depart: Pose2D
    blind: bool = False
    last_scan_end: float = 0.0

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            now = time.monotonic()
            self.world.advance(now)
            if not self.blind:
                pose = self.world.observed_pose()
                self.bus.publish(SCAN, clear_scan(now - SCAN_S))
                self.bus.publish(POSE, PoseStamped(now - SCAN_S, pose))
                self.bus.publish(FRAMES, frames_for(pose, self.depart, now))
                self.last_scan_end = now
            deadline += SCAN_S
            await asyncio.sleep(max(0.0, deadline - loop.time()))


@njit(cache=True, nogil=True)
def burn(n: int) -> float:
    """CPU-heavy numba work without the GIL, like a scan matcher's inner loop."""
    acc = 0.0
    for i in range(n):
        acc += math.sqrt(i + acc % 7.0)
    return acc


class Load:
    """Back-to-back ~50 ms kernel calls in one thread, with numpy glue (GIL) between them."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.calls = 0
        burn(1000)  # compile before the measurement
        t = time.perf_counter()
        burn(2_000_000)
        per = (time.perf_counter() - t) / 2_000_000
        self.n = max(1, int(0.05 / per))

    def run(self) -> None:
        rng = np.random.default_rng(0)
        while not self.stop.is_set():
            burn(self.n)
            np.sort(rng.random(20_000))
            self.calls += 1

    def run_python(self) -> None:
        """The worst case: pure-Python work holding the GIL (released every switch interval)."""
        while not self.stop.is_set():
            acc = 0.0
            for i in range(200_000):
                acc += (i % 7) * 0.5
            self.calls += 1


class SlamLoad:
    """The real thing: our gmapping (30 particles, every scan) on a real laser log, looped in
    a worker thread of the same process, as the SLAM plugin runs it on a robot."""

    def __init__(self, log: Path) -> None:
        from robotd.slam.carmen import CarmenLog, LaserReading
        from robotd.slam.config import SlamConfig

        self.config = SlamConfig(
            particles=30, linearUpdate=0.0, angularUpdate=0.0, maxUrange=49.9, maxRange=49.9
        )
        self.scans = [r for r in CarmenLog(log) if isinstance(r, LaserReading)][:400]
        self.stop = threading.Event()
        self.calls = 0
        self.run_once(5)  # compile (or load the cached kernels) before the measurement

    def run_once(self, limit: int | None = None) -> None:
        from robotd.slam.rbpf import Rbpf

        slam = Rbpf(self.config)
        for r in self.scans[:limit]:
            if self.stop.is_set():
                return
            slam.process(r.stamp, r.odom, r.angles, r.ranges)
            self.calls += 1

    def run(self) -> None:
        while not self.stop.is_set():
            self.run_once()


def stats_ms(xs: list[float]) -> str:
    a = np.asarray(xs) * 1000.0
    return (
        f"n={a.size} median={np.median(a):.2f} p99={np.percentile(a, 99):.2f} max={a.max():.2f} ms"
    )


async def wait_status(
    sub: Subscription[NavStatus], goal_id: int, until: Callable[[NavStatus], bool]
) -> NavStatus:
    while True:
        s = await sub.get()
        if s.goal_id == goal_id and until(s):
            return s


def circle_obs(pose: Pose2D, depart: Pose2D) -> C.Observation:
    return C.observe(CENTER_IN_MAP.inverse() @ pose, depart)


def far_goal(world: Unicycle, depart: Pose2D, d: float, goal_id: int) -> NavGoal:
    """A goal 170° on counter-clockwise from where the robot truly is: not reached within
    a measurement (≈ 4.5 m of arc), and never behind it."""
    theta = wrap_angle(circle_obs(world.pose, depart).theta + math.radians(170.0))
    return NavGoal(time.monotonic(), d, theta, None, 1, goal_id)


async def bench_bus(robot: RobotConfig, args: argparse.Namespace) -> None:
    bus = Bus()
    threads = concurrent.futures.ThreadPoolExecutor(max_workers=3)

    def ctx(name: str) -> PluginContext:
        return PluginContext(name, bus, robot, get_logger(name), threads, lambda: threads)

    start_center = Pose2D(RADIUS, 0.0, math.pi / 2)  # on the circle, tangential, centre left
    depart = depart_pose(start_center)
    world = Unicycle(CENTER_IN_MAP @ start_center, UnicycleNoise(), seed=1)
    link: BaseLink
    if args.base == "emulated":
        link = EmulatedKobukiBase(world, Path(tempfile.mkdtemp(prefix="robotd-bench-")))
    else:
        link = KinematicBase(world)
    rec = link.rec
    senses = Senses(bus, world, depart)
    commands = bus.subscribe(CMD_VEL, "queue", maxsize=100_000, name="bench.cmd_vel")
    statuses = bus.subscribe(NAV_STATUS, "queue", maxsize=100_000, name="bench.status")
    load = Load()
    slam_load = SlamLoad(args.slam_log) if args.slam_log.is_file() else None
    tasks = [
        asyncio.create_task(SafetyPlugin(robot).run(ctx("safety")), name="bench.safety"),
        asyncio.create_task(NavPlugin(robot).run(ctx("nav")), name="bench.nav"),
        asyncio.create_task(link.run(ctx("base")), name="bench.base"),
        asyncio.create_task(senses.run(), name="bench.senses"),
    ]
    loop = asyncio.get_running_loop()
    try:
        await statuses.get()
        goal_id = 1
        results: dict[str, tuple[list[float], list[float]]] = {}
        phases: list[tuple[str, Any]] = [
            ("no load", None),
            ("numba load", load.run),
            ("GIL load", load.run_python),
        ]
        if slam_load is not None:
            phases.append(("SLAM load", slam_load.run))
        for label, work in phases:
            loaded = work is not None
            load_future = None
            if work is not None:
                load.stop.clear()
                if slam_load is not None:
                    slam_load.stop.clear()
                load_future = loop.run_in_executor(threads, work)
            goal_id += 1
            bus.publish(NAV_GOAL, far_goal(world, depart, RADIUS, goal_id))
            while commands.get_nowait() is not None:
                pass
            t0 = time.monotonic()
            rec.samples.clear()
            await asyncio.sleep(args.circle_s)
            stamps = []
            while (c := commands.get_nowait()) is not None:
                if c.source is VelocitySource.CONTROLLER:
                    stamps.append(c.stamp)
            periods = [b - a for a, b in itertools.pairwise(stamps)]
            settle = t0 + (3.0 if not loaded else 0.0)
            radial = [circle_obs(p, depart).d - RADIUS for t, p in rec.samples if t >= settle]
            results[label] = (periods, radial)
            if load_future is not None:
                load.stop.set()
                if slam_load is not None:
                    slam_load.stop.set()
                await load_future
        print(f"== closed loop on the bus ({args.base} base at 50 Hz, noisy pose at 10 Hz) ==")
        for label, (periods, radial) in results.items():
            rms = math.sqrt(statistics.fmean(e * e for e in radial))
            print(f"[{label:10}] control period: {stats_ms(periods)}")
            print(
                f"[{label:10}] radial error on the {RADIUS} m circle: RMS {rms * 100:.2f} cm, "
                f"max {max(abs(e) for e in radial) * 100:.2f} cm over {len(radial)} samples"
            )
        base_p99 = np.percentile(results["no load"][0], 99)
        for label in [p for p, _ in phases if p != "no load"]:
            ratio = np.percentile(results[label][0], 99) / base_p99
            print(f"p99 period ratio {label} / no load: {ratio:.3f}")
        print(f"load calls: {load.calls} (numba chunks of ~50 ms, then Python loops)")

        # θ goals on the bus, with a radius change on the way.
        errors = []
        for d, theta_deg, direction in ((RADIUS, 40.0, 0), (1.1, 80.0, 1), (1.8, 10.0, -1)):
            goal_id += 1
            bus.publish(
                NAV_GOAL,
                NavGoal(time.monotonic(), d, math.radians(theta_deg), None, direction, goal_id),
            )
            async with asyncio.timeout(300):
                s = await wait_status(
                    statuses, goal_id, lambda s: s.state in (NavState.REACHED, NavState.BLOCKED)
                )
            end = circle_obs(world.pose, depart)
            err = math.degrees(C.remaining_angle(end.theta, math.radians(theta_deg), 0))
            errors.append(abs(err))
            print(
                f"goal (d={d} m, θ={theta_deg}°): {s.state.value}; truth d={end.d:.3f} m "
                f"θ error {err:+.2f}°, camera (α) {math.degrees(end.alpha):+.1f}°"
            )
        print(f"θ goals on the bus: max |error| {max(errors):.2f}° over {len(errors)} goals")

        goal_id = await bench_blind(bus, senses, rec, statuses, goal_id, args.blind)

        # Bumper presses while driving along the circle, with the load running.
        load.stop.clear()
        load_future = loop.run_in_executor(threads, load.run)
        rng = np.random.default_rng(7)
        for _ in range(args.presses):
            goal_id += 1
            bus.publish(NAV_GOAL, far_goal(world, depart, 1.8, goal_id))
            await asyncio.sleep(0.3 + 0.3 * float(rng.random()))
            link.press(BumperBits.CENTRE)
            async with asyncio.timeout(10):
                await wait_status(statuses, goal_id, lambda s: s.state is NavState.BLOCKED)
            link.press(BumperBits(0))
            await asyncio.sleep(1.2)  # the back-off (0.1 m at 0.1 m/s) completes
        load.stop.set()
        await load_future
        print(
            f"bumper press -> stop at the base ({len(rec.press_times)} presses, numba load on, "
            f"{args.base} base): {stats_ms(rec.stop_latencies)}"
        )
    finally:
        load.stop.set()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        threads.shutdown(wait=True)


async def bench_blind(
    bus: Bus,
    senses: Senses,
    rec: Recorder,
    statuses: Subscription[NavStatus],
    goal_id: int,
    trials: int,
) -> int:
    """The lidar goes silent (SLAM's pose stops with it) and comes back, while the robot
    drives along its circle and while it turns in place (the start of a radius change):
    time from the last revolution's end until the base is still, what it travelled and
    turned meanwhile, and time from the first revolution back until it moves again."""
    for doing in ("along the circle", "turning in place"):
        still_s, dist_m, turn_deg, again_s = [], [], [], []
        for k in range(trials):
            goal_id += 1
            if doing == "along the circle":
                bus.publish(NAV_GOAL, far_goal(senses.world, senses.depart, RADIUS, goal_id))
                async with asyncio.timeout(30):
                    await wait_status(statuses, goal_id, lambda s: s.reason == "circle")
                await asyncio.sleep(1.0)
            else:  # a radius change begins with a quarter turn at the controller's rate
                d = RADIUS - 0.3 if k % 2 else RADIUS + 0.3
                bus.publish(NAV_GOAL, far_goal(senses.world, senses.depart, d, goal_id))
                async with asyncio.timeout(30):
                    await wait_status(statuses, goal_id, lambda s: s.reason == "radius")
                await asyncio.sleep(0.15)
            senses.blind = True
            await asyncio.sleep(SCAN_S)  # the revolution under way when it went silent
            silent = senses.last_scan_end
            await asyncio.sleep(3.0)
            window = [(t, p) for t, p in rec.samples if t >= silent]
            start, end = window[0][1], window[-1][1]
            still_at = window[-1][0]
            for (t, a), (_, b) in zip(reversed(window[:-1]), reversed(window[1:]), strict=True):
                if not a.is_close(b, 1e-9):
                    break
                still_at = t
            still_s.append(still_at - silent)
            dist_m.append(math.hypot(end.x - start.x, end.y - start.y))
            turn_deg.append(abs(math.degrees(wrap_angle(end.theta - start.theta))))
            while statuses.get_nowait() is not None:  # what came before the lidar is back
                pass
            senses.blind = False
            back = time.monotonic()
            async with asyncio.timeout(30):
                await wait_status(statuses, goal_id, lambda s: s.state is NavState.MOVING)
            await asyncio.sleep(0.5)
            moved = next(t for t, p in rec.samples if t >= back and not p.is_close(end, 1e-6))
            again_s.append(moved - back)
        print(f"== blind lidar {trials} times, {doing} (kinematic base: no ramp) ==")
        print(
            f"still after the last revolution: {stats_ms(still_s)}; travelled median "
            f"{np.median(dist_m) * 100:.1f} cm max {max(dist_m) * 100:.1f} cm; turned median "
            f"{np.median(turn_deg):.2f}° max {max(turn_deg):.2f}°"
        )
        print(f"moving again after the first revolution back: {stats_ms(again_s)}")
    return goal_id


def bench_sim_goals(robot: RobotConfig, n: int) -> None:
    """θ goals in simulated time: the pure controller and the noisy unicycle, 10 Hz."""
    cfg = robot.nav.controller
    rng = np.random.default_rng(3)
    dt = 1.0 / cfg.rate_hz
    depart = depart_pose(Pose2D(RADIUS, 0.0, 0.0))
    world = Unicycle(Pose2D(RADIUS, 0.0, math.pi / 2), UnicycleNoise(), seed=5)
    theta_err, d_err, alpha = [], [], []
    for _ in range(n):
        target = C.Target(float(rng.uniform(0.8, 2.2)), float(rng.uniform(-math.pi, math.pi)))
        state = C.start(cfg, target, C.observe(world.observed_pose(), depart))
        for _ in range(20_000):
            cmd = C.step(cfg, state, C.observe(world.observed_pose(), depart), dt)
            state = cmd.state
            world.drive(cmd.v, cmd.omega)
            world.advance(world.t + dt)
            if state.phase is C.Phase.REACHED:
                break
        end = C.observe(world.pose, depart)
        theta_err.append(abs(math.degrees(C.remaining_angle(end.theta, target.theta, 0))))
        d_err.append(abs(end.d - target.d))
        alpha.append(abs(math.degrees(end.alpha)))
    print(f"== {n} random goals in simulated time (pure controller, noisy unicycle) ==")
    print(
        f"θ error: median {np.median(theta_err):.2f}° max {max(theta_err):.2f}°; "
        f"d error: median {np.median(d_err) * 100:.1f} cm max {max(d_err) * 100:.1f} cm; "
        f"camera off-centre |α|: max {max(alpha):.1f}°"
    )


def mission_of(state_dir: Path) -> MissionStatus | None:
    """A robot's last recorded mission state, None if it recorded none."""
    last = None
    paths = sorted((state_dir / "recordings").glob("*.mcap"))
    with contextlib.suppress(RecordingError):
        for item in read_messages(paths, {"mission"}):
            if isinstance(item.msg, MissionStatus):
                last = item.msg
    return last


def report_sim(runs: list[Path]) -> None:
    """Score `robotd sim` runs from their ground truth (truth.jsonl) and recordings: per
    robot the angle it truly went round the scene centre (net, and the most it was ever
    past its start), collisions, and the mission it recorded."""
    print("run | robot | went round | most past start | collisions | mission")
    totals = {"robots": 0, "completed": 0, "collisions": 0}
    for run in runs:
        truth = read_truth(run / "truth.jsonl")
        center: list[float] = truth.header["center"]  # type: ignore[assignment]
        cx, cy = center
        names = [r["name"] for r in truth.header["robots"]]  # type: ignore[attr-defined]
        for i, name in enumerate(names):
            bearing = np.unwrap(np.arctan2(truth.poses[:, i, 1] - cy, truth.poses[:, i, 0] - cx))
            went = np.degrees(bearing - bearing[0])
            hits = sum(1 for c in truth.collisions if c["robot"] == name)
            mission = mission_of(run / name / "state")
            if mission is None:
                said = "none recorded"
            else:
                t = mission.time_s(mission.stamp)
                said = (
                    f"{mission.goals_reached}/{mission.goals_total} goals, "
                    f"{mission.detours} detours, "
                    + ("completed" if mission.completed else f"not completed {mission.gave_up!r}")
                    + (f" in {t:.0f} s" if t is not None and mission.completed else "")
                )
            totals["robots"] += 1
            totals["completed"] += bool(mission and mission.completed)
            totals["collisions"] += hits
            print(
                f"{run.name} | {name} | {went[-1]:+.1f}° | {max(0.0, went.max() - 360.0):.1f}° "
                f"| {hits} | {said}"
            )
    print(
        f"{totals['completed']}/{totals['robots']} missions completed, "
        f"{totals['collisions']} collisions, over {len(runs)} runs"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--circle-s", type=float, default=20.0, help="seconds per load phase")
    parser.add_argument(
        "--slam-log",
        type=Path,
        default=Path(__file__).resolve().parents[2]
        / "shared/datasets/carmen/intel-corrected.log.gz",
        help="CARMEN log the real-SLAM load phase loops over (phase skipped if absent)",
    )
    parser.add_argument("--presses", type=int, default=20)
    parser.add_argument("--blind", type=int, default=10, help="lidar silences to measure")
    parser.add_argument("--sim-goals", type=int, default=20)
    parser.add_argument(
        "--base",
        choices=["kinematic", "emulated"],
        default="kinematic",
        help="emulated: the Kobuki emulator on a pty + the driver (needs the drivers branch)",
    )
    parser.add_argument(
        "--sim",
        type=Path,
        nargs="+",
        help="only score these `robotd sim` output folders (truth and recordings)",
    )
    args = parser.parse_args()
    if args.sim:
        report_sim(args.sim)
        return
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    robot = parse_config({"name": "bench", "state_dir": "/tmp/robotd-bench"}, "<bench>", {})
    bench_sim_goals(robot, args.sim_goals)
    asyncio.run(bench_bus(robot, args))


if __name__ == "__main__":
    main()
