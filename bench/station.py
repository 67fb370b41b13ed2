"""Operator station benchmark (issue 16), one run on a simulated fleet.

A world with N robots (emulators on ptys in this process), N unchanged ``robotd --config``
daemons and ``robotd station`` (the configs ``robotd sim --station`` writes), and a client
speaking the Foxglove protocol (tests/foxglove_client.py) subscribed to every channel, as
an operator's Foxglove with the layout open would be. Prints:

- click → moving: a centre published on ``/<robot>/clicked_point`` until the world's truth
  shows the robot moving (pose changed by 1 mm or 0.1°), once per robot from rest (the
  planner starts its circle on the first centre only; ``--robots`` sets the sample count);
- ``stop --all`` acknowledged: one stop to every robot at once over the station's links
  until the last acknowledgement (in process), and the CLI's wall time (Python start
  included);
- the station's CPU (% of one core) for N circling robots with that client attached;
- each robot's CPU with and without a station, measured in windows (on, off, off, on) of
  one run while the robots circle; then the stops (the robots stop).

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
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml

from robotd.sim.emulators import start_emulators
from robotd.sim.launcher import (
    Progress,
    RobotRun,
    admit_station,
    free_tcp_ports,
    robot_config,
    start_daemon,
    start_station,
    station_config,
    stop_daemons,
    stop_station,
    write_fleet_key,
)
from robotd.sim.report import read_proc_usage
from robotd.sim.scene import load_scene
from robotd.sim.world import World, WorldParams
from robotd.station.config import load_station_config
from robotd.station.link import RobotLink
from tests.foxglove_client import FoxgloveClient

MOVED_M = 1e-3
MOVED_RAD = math.radians(0.1)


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
            await stop_station(self.station, Progress())
            self.station = None

    def report(self, name: str) -> dict[str, Any]:
        assert self.client is not None
        return (self.client.latest(f"/{name}/status") or {}).get("report") or {}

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
    loop = asyncio.get_running_loop()

    async def one(run: RobotRun) -> None:
        while b"READY=1" not in (await loop.sock_recv(run.notify, 4096)).split(b"\n"):
            pass

    async with asyncio.timeout(240):
        await asyncio.gather(*(one(r) for r in runs))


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


async def window(fleet: Fleet, seconds: float) -> tuple[list[float], float | None]:
    """Each daemon's CPU (% of a core) over ``seconds``, and the station's if attached."""
    pids = [r.process.pid for r in fleet.runs if r.process is not None]
    station = fleet.station.pid if fleet.station is not None else None
    before = [cpu_s(p) for p in pids]
    st0 = cpu_s(station) if station else 0.0
    t = time.monotonic()
    await asyncio.sleep(seconds)
    wall = time.monotonic() - t
    robots = [100 * (cpu_s(p) - b) / wall for p, b in zip(pids, before, strict=True)]
    return robots, (100 * (cpu_s(station) - st0) / wall if station else None)


async def bench(args: argparse.Namespace, out: Path) -> None:
    world = await asyncio.to_thread(warm_world, args.scene, args.robots, args.seed)
    ports = free_tcp_ports(2 * args.robots)
    write_fleet_key(out / "fleet.key")
    write_fleet_key(out / "operator.key")
    runs = []
    for i, name in enumerate(world.names):
        directory = out / name
        directory.mkdir()
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_NONBLOCK)
        notify.bind(str(directory / "notify.sock"))
        runs.append(RobotRun(i, name, directory, ports[i], notify))
    operator_ports = ports[args.robots :]
    (out / "station.yaml").write_text(yaml.safe_dump(station_config(runs, operator_ports)))
    for run in runs:
        cfg = robot_config(run, runs, out / "fleet.key", record=False)
        admit_station(cfg, out / "operator.key", operator_ports[run.index])
        run.config_path.write_text(yaml.safe_dump(cfg))
    emulators = await start_emulators(world, [r.directory for r in runs])
    fleet = Fleet(world, runs, out)
    try:
        for run in runs:
            await start_daemon(run)
        await wait_ready(runs)
        await fleet.attach()
        clicks = [await fleet.click(i) for i in range(len(runs))]
        with_station: list[list[float]] = []
        without: list[list[float]] = []
        station_cpu = []
        for attached in (True, False, False, True):
            if attached and fleet.station is None:
                await fleet.attach()
            elif not attached and fleet.station is not None:
                await fleet.detach()
            await asyncio.sleep(2.0)
            robots, station = await window(fleet, args.window_s)
            (with_station if attached else without).append(robots)
            if station is not None:
                station_cpu.append(station)
        acks, cli = await stop_all_acks(out, args.stops)
    finally:
        await fleet.detach()
        await stop_daemons(runs, Progress())
        await emulators.stop()
        world.close()
        for run in runs:
            run.notify.close()

    def med(xs: list[float]) -> str:
        mid, top = statistics.median(xs) * 1000, max(xs) * 1000
        return f"median {mid:6.0f} ms  (max {top:.0f}, n={len(xs)})"

    print(f"load before: {args.load}; after: {os.getloadavg()}")
    print(f"click → moving               {med(clicks)}   target < 500 ms")
    print(f"stop --all acked (in process) {med(acks)}   target < 300 ms")
    print(f"stop --all CLI wall           {med(cli)}   (Python start included)")
    print(
        f"station CPU, {len(runs)} robots         "
        f"{' '.join(f'{c:.1f}' for c in station_cpu)} % of a core   target < 10 %"
    )
    print("robot CPU % of a core         with station (2 windows)   without (2 windows)   change")
    for i, run in enumerate(runs):
        on = statistics.mean(w[i] for w in with_station)
        off = statistics.mean(w[i] for w in without)
        print(f"  {run.name:10s}                  {on:6.1f}                  {off:6.1f}"
              f"          {100 * (on - off) / off:+5.1f} %")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--scene", default="chair_and_box")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--stops", type=int, default=10)
    parser.add_argument("--window-s", type=float, default=6.0)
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
