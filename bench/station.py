"""Operator station benchmark (issue 16), one run on a simulated fleet.

A world with N robots (emulators on ptys in this process), N unchanged ``robotd --config``
daemons and ``robotd station`` (the configs ``robotd sim --station`` writes), and a client
speaking the Foxglove protocol (tests/station/support_foxglove.py) subscribed to every channel, as
an operator's Foxglove with the layout open would be. Prints:

- click → moving: a centre published on ``/<robot>/clicked_point`` until the world's truth
  shows the robot moving (pose changed by 1 mm or 0.1°), once per robot from rest (the
  planner starts its circle on the first centre only; ``--robots`` sets the sample count);
- ``stop --all`` acknowledged: one stop to every robot at once over the station's links
  until the last acknowledgement (in process), and the CLI's wall time (Python start
  included);
- the station's CPU (% of one core) for N circling robots with that client attached;
- each robot's CPU with and without a station, in ``--blocks`` blocks of four windows
  (on, off, off, on) of one run while the robots circle. A window counts only if every
  robot moved (the world's truth) through at least ``MOVING_SHARE`` of it: a robot that
  finished its circle or waits at a goal costs less CPU whatever the station does. A robot
  that finished is sent round again at the next attach (a click after a mission starts a
  new one). Per robot: the medians with and without, and the median of the paired
  differences (each "on" window against the mean of its block's "off" ones); and what the
  robot itself counts it spent sending to the station (``robotd ctl status``: reports,
  scans and maps built, compressed, sealed and written), which the window-to-window noise
  of a whole daemon's CPU on a shared machine does not drown;
- the clicks: ``--clicks`` per robot, each from rest (a stop to the fleet in between).

Run: ``flock /work/locks/cpu .venv/bin/python bench/station.py [--robots 3] [--window-s 8]``

Targets: click → moving < 0.5 s; stop --all < 0.3 s; station < 10 % of a core for 3
robots; robots' CPU within 2 % with a station. The machine is shared: medians, side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from robotd.config import load_config
from robotd.nav.ctl.cli import call, socket_path
from robotd.sim.emulators import start_emulators
from robotd.sim.fleet_files import free_tcp_ports, load_template, template_paths, write_fleet_files
from robotd.sim.launcher import Progress
from robotd.sim.report import read_proc_usage
from robotd.sim.scene import load_scene
from robotd.sim.supervisor import EventLog
from robotd.sim.units import (
    RobotRun,
    first_ready,
    fleet_runs,
    start_station,
    start_units,
    stop_station,
    stop_units,
)
from robotd.sim.world import World, WorldParams
from robotd.station.config import load_station_config
from robotd.station.link import RobotLink
from tests.station.support_foxglove import FoxgloveClient

MOVED_M = 1e-3
MOVED_RAD = math.radians(0.1)
MOVING_SHARE = 0.8
"""A CPU window counts if every robot moved through this share of its 0.5 s steps."""
STEP_S = 0.5


def warm_world(scene: str, n: int, seed: int) -> World:
    """The world with its kernels compiled (off the loop: this process runs the emulators)."""
    t0 = time.monotonic()
    world = World(load_scene(scene), n, params=WorldParams(), seed=seed, t0=t0)
    world.revolution(0, t0)
    world.feedback(0, t0 + 0.05)
    return world


class Fleet:
    def __init__(self, world: World, runs: list[RobotRun], out: Path) -> None:
        self.world, self.runs, self.out = world, runs, out
        self.station: asyncio.subprocess.Process | None = None
        self.client: FoxgloveClient | None = None

    async def attach(self) -> FoxgloveClient:
        """Start the station, connect a client, subscribe to everything, wait for reports."""
        self.station, url = await start_station(self.out)
        client = self.client = await FoxgloveClient.connect(url)
        async with asyncio.timeout(120):
            for run in self.runs:
                await client.subscribe(f"/{run.name}/status")
            await client.until(lambda: all(self.report(r.name).get("pose") for r in self.runs))
        await client.subscribe_all()
        return client

    async def detach(self) -> None:
        if self.client is not None:
            await self.client.close()
            self.client = None
        if self.station is not None:
            await stop_station(self.station, Progress().line)
            self.station = None

    def report(self, name: str) -> dict[str, Any]:
        assert self.client is not None
        return (self.client.latest(f"/{name}/status") or {}).get("report") or {}

    async def stop_all(self) -> None:
        """A stop to every robot from the panel's button; back when all stand still."""
        assert self.client is not None
        chan = await self.client.advertise("/fleet/stop", "std_msgs/Empty")
        await self.client.publish(chan, {})
        async with asyncio.timeout(10):
            while True:
                await asyncio.sleep(STEP_S)
                if not any(self.moved_in(i, STEP_S) for i in range(len(self.runs))):
                    return

    def moved_in(self, i: int, seconds: float) -> bool:
        """Whether robot ``i`` moved over the last ``seconds`` (the world's truth)."""
        now = time.monotonic()
        a, b = self.world.pose_at(i, now - seconds), self.world.pose_at(i, now)
        turned = abs(math.remainder(b.theta - a.theta, 2 * math.pi))
        return math.hypot(b.x - a.x, b.y - a.y) > MOVED_M or turned > MOVED_RAD

    async def keep_circling(self) -> None:
        """Send round again each robot whose mission has ended (needs the client)."""
        for i, run in enumerate(self.runs):
            mission = self.report(run.name).get("mission") or {}
            if mission.get("completed") or mission.get("gave_up"):
                await self.click(i)

    async def click(self, i: int) -> float:
        """Seconds from a published centre to robot ``i`` moving in the world."""
        assert self.client is not None
        name = self.runs[i].name
        chan = await self.client.advertise(f"/{name}/clicked_point", "geometry_msgs/PointStamped")
        cx, cy = self.world.center_in_map(i)
        start = self.world.pose_at(i, time.monotonic())
        msg = {"header": {"frame_id": f"{name}/map"}, "point": {"x": cx, "y": cy, "z": 0.0}}
        sent = time.monotonic()
        await self.client.publish(chan, msg)
        async with asyncio.timeout(10):
            while True:
                now = time.monotonic()
                pose = self.world.pose_at(i, now)
                turned = abs(math.remainder(pose.theta - start.theta, 2 * math.pi))
                if math.hypot(pose.x - start.x, pose.y - start.y) > MOVED_M or turned > MOVED_RAD:
                    return now - sent
                await asyncio.sleep(0.002)


async def wait_ready(runs: list[RobotRun]) -> None:
    """Every unit's first READY=1."""
    async with asyncio.timeout(240):
        await asyncio.gather(*(first_ready(r) for r in runs))


async def stop_all_acks(out: Path, repeats: int) -> tuple[list[float], list[float]]:
    """(in-process ack times, CLI wall times) of a stop to every robot at once."""
    cfg = load_station_config(out / "station.yaml")
    key = cfg.resolve(cfg.key_file).read_bytes().strip()
    links = [RobotLink(cfg, r, key) for r in cfg.robots]
    tasks = [asyncio.create_task(link.run()) for link in links]
    acks = []
    try:
        async with asyncio.timeout(30):
            await asyncio.gather(*(link.ready.wait() for link in links))
        for _ in range(repeats):
            t = time.monotonic()
            replies = await asyncio.gather(*(link.stop() for link in links))
            acks.append(time.monotonic() - t)
            assert all(a.ok for a in replies), replies
            await asyncio.sleep(0.2)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    cli = []
    for _ in range(3):
        t = time.monotonic()
        done = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "robotd", "station", "--config", str(out / "station.yaml"),
            "stop", "--all", stdout=subprocess.DEVNULL,
        )  # fmt: skip
        assert await done.wait() == 0
        cli.append(time.monotonic() - t)
    return acks, cli


def cpu_s(pid: int) -> float:
    usage = read_proc_usage(pid)
    return 0.0 if usage is None else usage[0]


def send_cpu_s(control_socket: Path) -> float:
    """The CPU seconds a robot spent sending to stations (its operator plugin's own count,
    ``robotd ctl status``); 0 before any station attached."""
    links = call(control_socket, {"cmd": "status"}).get("operator")
    return 0.0 if not links else float(links["send_cpu_s"])


@dataclass
class Window:
    attached: bool
    robots: list[float]
    """Each daemon's CPU, % of a core."""
    sending: list[float]
    """Each daemon's CPU spent sending to the station (its own count), % of a core."""
    station: float | None
    moving: bool
    """Every robot moved through MOVING_SHARE of the window's steps."""


async def window(fleet: Fleet, seconds: float) -> Window:
    """Each daemon's CPU (% of a core) over ``seconds``, the station's if attached, and
    whether every robot kept moving meanwhile."""
    pids = [pid for r in fleet.runs if r.unit is not None and (pid := r.unit.pid)]
    station = fleet.station.pid if fleet.station is not None else None
    sockets = [socket_path(load_config(r.config_path)) for r in fleet.runs]
    sent = await asyncio.to_thread(lambda: [send_cpu_s(p) for p in sockets])
    before = [cpu_s(p) for p in pids]
    st0 = cpu_s(station) if station else 0.0
    t = time.monotonic()
    steps = [0] * len(fleet.runs)
    n = 0
    while (left := t + seconds - time.monotonic()) > 0:
        await asyncio.sleep(min(STEP_S, left))
        n += 1
        for i in range(len(fleet.runs)):
            steps[i] += fleet.moved_in(i, STEP_S)
    wall = time.monotonic() - t
    robots = [100 * (cpu_s(p) - b) / wall for p, b in zip(pids, before, strict=True)]
    after = await asyncio.to_thread(lambda: [send_cpu_s(p) for p in sockets])
    sending = [100 * (a - b) / wall for a, b in zip(after, sent, strict=True)]
    cpu = 100 * (cpu_s(station) - st0) / wall if station else None
    moving = all(k >= MOVING_SHARE * n for k in steps)
    return Window(station is not None, robots, sending, cpu, moving)


async def bench(args: argparse.Namespace, out: Path) -> None:
    world = await asyncio.to_thread(warm_world, args.scene, args.robots, args.seed)
    runs = fleet_runs(out, world.names, free_tcp_ports(args.robots))
    templates = {n: load_template(p) for n, p in template_paths(world.names, None).items()}
    write_fleet_files(out, runs, templates, record=False, station=True)
    await asyncio.to_thread(world.compile_kernels)
    emulators = await start_emulators(world, [r.directory for r in runs])
    events = EventLog(out / "events.jsonl")
    tasks = start_units(runs, events)
    fleet = Fleet(world, runs, out)
    try:
        await wait_ready(runs)
        await fleet.attach()
        clicks = []
        for _ in range(args.clicks):
            clicks += [await fleet.click(i) for i in range(len(runs))]
            await asyncio.sleep(1.0)
            await fleet.stop_all()
        for i in range(len(runs)):
            await fleet.click(i)  # circling for the CPU windows
        windows: list[list[Window]] = []
        for b in range(args.blocks):
            windows.append([])
            for attached in (True, False, False, True):
                if attached and fleet.station is None:
                    await fleet.attach()
                elif not attached and fleet.station is not None:
                    await fleet.detach()
                if attached:
                    await fleet.keep_circling()
                await asyncio.sleep(args.settle_s)
                windows[-1].append(await window(fleet, args.window_s))
            moving = sum(w.moving for w in windows[-1])
            print(f"# block {b + 1}/{args.blocks}: {moving}/4 windows with every robot moving")
        acks, cli = await stop_all_acks(out, args.stops)
    finally:
        await fleet.detach()
        await stop_units(runs, tasks, Progress().line)
        events.close()
        await emulators.stop()
        world.close()

    def med(xs: list[float]) -> str:
        mid, top = statistics.median(xs) * 1000, max(xs) * 1000
        return f"median {mid:6.0f} ms  (max {top:.0f}, n={len(xs)})"

    print(f"load before: {args.load}; after: {os.getloadavg()}")
    print(f"click → moving               {med(clicks)}   target < 500 ms")
    print(f"stop --all acked (in process) {med(acks)}   target < 300 ms")
    print(f"stop --all CLI wall           {med(cli)}   (Python start included)")
    kept = [w for block in windows for w in block if w.moving]
    station_cpu = [w.station for w in kept if w.station is not None]
    print(
        f"station CPU, {len(runs)} robots          median {statistics.median(station_cpu):.1f} % "
        f"of a core (max {max(station_cpu):.1f}, n={len(station_cpu)})   target < 10 %"
    )  # fmt: skip
    print(
        f"robot CPU, % of a core ({len(kept)} of {4 * len(windows)} windows with every robot "
        "moving)\n  robot        with station   without   paired change (median)   "
        "sending to the station (own count)"
    )
    for i, run in enumerate(runs):
        on = [w.robots[i] for w in kept if w.attached]
        off = [w.robots[i] for w in kept if not w.attached]
        paired = []
        for block in windows:
            offs = [w.robots[i] for w in block if w.moving and not w.attached]
            if offs:
                base = statistics.mean(offs)
                paired += [w.robots[i] - base for w in block if w.moving and w.attached]
        change = statistics.median(paired) if paired else math.nan
        ref = statistics.median(off) if off else math.nan
        sending = [w.sending[i] for w in kept if w.attached]
        own = statistics.median(sending) if sending else math.nan
        print(f"  {run.name:10s}   {statistics.median(on) if on else math.nan:8.1f}"
              f"    {ref:8.1f}      {change:+5.2f} points ({100 * change / ref:+.1f} %,"
              f" n={len(paired)})   {own:.2f} points ({100 * own / ref:.1f} % of its CPU"
              f" without)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--scene", default="chair_and_box")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--stops", type=int, default=10)
    parser.add_argument("--window-s", type=float, default=8.0)
    parser.add_argument("--settle-s", type=float, default=3.0, help="after each attach/detach")
    parser.add_argument("--blocks", type=int, default=4, help="blocks of on, off, off, on")
    parser.add_argument("--clicks", type=int, default=3, help="clicks per robot, from rest")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    args.load = os.getloadavg()
    out = args.out or Path(tempfile.mkdtemp(prefix="station-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(bench(args, out))
    print(f"folder: {out}")


if __name__ == "__main__":
    main()
