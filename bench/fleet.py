"""Fleet benchmark (issue 18): N robots on this machine, each a real daemon in its own
process with the peers, merge and centre plugins over loopback (TCP, or Zenoh in peer or
client mode), and a feeder standing in for SLAM and the drivers (its map of the report's
room, a new version every second; its pose on its circle at 5 Hz). Maps:
:func:`robotd.merge.synthetic.fleet_maps`.

Run: ``flock /work/locks/cpu .venv/bin/python bench/fleet.py [--sizes 3 8 16]
[--transports tcp zenoh] [--zenoh-mode peer|client] [--duration 40] [--compare 8]
[--out /tmp/fleet-bench]`` (``--sizes`` with no value: the merge's own cost only)

For each N and transport it prints, per robot (medians over the robots, and the worst): CPU
(% of one core, daemon plus its merge process, over the measured window), bytes/s sent and
received as the peers plugin counts them (frames handed to TCP, or published once on Zenoh:
in peer mode Zenoh sends each publication to every subscriber, to the router in client
mode), connections (TCP: established links both ways; Zenoh: its sessions to peers and
routers); in client mode the router's CPU (it runs in a process of its own); the merge:
median search cycle and verification (ms, as computed in the merge process), cycles that
searched and that verified; the time from the start to the first robot with a merge in use
covering everyone, and from there to fleet-wide agreement (every robot using the same merge:
each one's rotations, brought into r00's frame, within 2° of r00's), also in r00's cycles.
``--compare N`` runs that size again with ``merge.share: false`` (every robot searches
alone) for the CPU saved.

Every robot is a separate process: on 2 cores, 16 or 32 robots starve each other, and the
figures then show this machine's limit, not the software's (see docs/fleet.md).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.config import RobotConfig, parse_config
from robotd.frames import Pose2D, wrap_angle
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.worker import AGREE_TOL, in_our_frame
from robotd.messages import CENTER, MAP, MERGE, POSE, OccupancyGrid, PoseStamped, SceneCenter
from robotd.plugins import Plugin, PluginContext
from robotd.section import Section
from robotd.state import write_atomic

ROOT = Path(__file__).resolve().parents[1]
MAP_PERIOD_S = 1.0
"""How often a feeder publishes a new version of its map (SLAM's pace)."""
POSE_PERIOD_S = 0.2
BOOT_LIMIT_S = 600.0
"""How long the members have to come up (the measured window starts once all are)."""
CLK_TCK = os.sysconf("SC_CLK_TCK")


def grid_of(m: GridMap, version: int) -> OccupancyGrid:
    data = np.full(m.codes.shape, -1, np.int8)
    data[m.codes == FREE] = 0
    data[m.codes == OCC] = 100
    return OccupancyGrid(0.0, m.resolution, Pose2D(m.origin[0], m.origin[1], 0.0), data, version)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [int(s.getsockname()[1]) for s in socks]
    for s in socks:
        s.close()
    return ports


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds (from /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# --- one robot (a member process) ------------------------------------------------------------


def feeder(
    m: GridMap, ready: Path, go: Path, records: list[dict[str, Any]]
) -> type[Plugin[Section]]:
    class Feed(Plugin[Section]):
        """SLAM's and the drivers' stand-in: centre, pose at 5 Hz, map every second; and
        the merge results, recorded."""

        name = "feed"

        async def run(self, ctx: PluginContext) -> None:
            from robotd.merge.params import params_from
            from robotd.merge.verify import warm_up

            await ctx.in_process(warm_up, params_from(self.robot.merge))  # pool up, numba in
            await asyncio.to_thread(ready.touch)
            start_at, _ = await wait_for_go(go)
            await asyncio.sleep(max(0.0, start_at - time.time()))
            ctx.bus.publish(CENTER, SceneCenter(time.monotonic(), *m.center))
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._record(ctx))
                version, next_map = 0, time.monotonic()
                angle = 0.0
                while True:
                    now = time.monotonic()
                    if now >= next_map:
                        version += 1
                        ctx.bus.publish(MAP, grid_of(m, version))
                        next_map = now + MAP_PERIOD_S
                    angle += 0.05
                    x, y = m.center[0] + 2.0 * math.cos(angle), m.center[1] + 2.0 * math.sin(angle)
                    pose = Pose2D(x, y, angle + math.pi / 2)
                    ctx.bus.publish(POSE, PoseStamped(time.monotonic(), pose))
                    await asyncio.sleep(POSE_PERIOD_S)

        async def _record(self, ctx: PluginContext) -> None:
            with ctx.bus.subscribe(MERGE, "queue", 256, name="feed") as sub:
                async for res in sub:
                    records.append(
                        {
                            "t": time.time(),
                            "accepted": res.accepted,
                            "order": res.order,
                            "ms": res.compute_ms,
                            "current": res.current,
                        }
                    )

    return Feed


def window_of(go: Path) -> tuple[float, float]:
    """The measured window (wall clock), once the parent has written it: every robot up."""
    while not go.exists():
        time.sleep(0.1)
    start_at, end_at = json.loads(go.read_text())
    return float(start_at), float(end_at)


async def wait_for_go(go: Path) -> tuple[float, float]:
    return await asyncio.to_thread(window_of, go)


async def run_member(robot: RobotConfig, m: GridMap, ready: Path, go: Path) -> dict[str, Any]:
    from robotd.center.plugin import CenterPlugin
    from robotd.daemon import Daemon
    from robotd.merge.plugin import MergePlugin
    from robotd.net.peers_plugin import PeersPlugin

    records: list[dict[str, Any]] = []
    classes = {
        "feed": feeder(m, ready, go, records),
        "peers": PeersPlugin,
        "merge": MergePlugin,
        "center": CenterPlugin,
    }
    daemon = Daemon(robot, classes)
    plugins = {s.name: s.plugin for s in daemon.supervised}
    task = asyncio.create_task(daemon.run())
    start_at, end_at = await wait_for_go(go)
    await asyncio.sleep(max(0.0, start_at - time.time()))

    def cpu() -> float:
        own = resource.getrusage(resource.RUSAGE_SELF)
        pool = daemon._processes
        children = [] if pool is None else list(getattr(pool, "_processes", {}) or {})
        return own.ru_utime + own.ru_stime + sum(proc_cpu_s(pid) for pid in children)

    peers: Any = plugins["peers"]

    def traffic() -> tuple[int, int]:
        got = sum(s.bytes_in for s in peers.links.values())
        if robot.net.transport == "zenoh":
            return got, peers.transport.bytes_out
        return got, sum(s.bytes_out for s in peers.links.values())

    cpu0, (in0, out0), t0 = cpu(), traffic(), time.time()
    await asyncio.sleep(max(0.0, end_at - time.time()))
    cpu1, (in1, out1), t1 = cpu(), traffic(), time.time()
    merge = plugins["merge"]
    if robot.net.transport == "zenoh":
        connections = peers.transport.connections()
    else:  # established links, both directions
        connections = sum((s.connects_out > 0) + (s.accepts_in > 0) for s in peers.links.values())
    daemon.request_stop("bench over")
    await task
    return {
        "name": robot.name,
        "cpu_s": cpu1 - cpu0,
        "window_s": t1 - t0,
        "bytes_in": in1 - in0,
        "bytes_out": out1 - out0,
        "connections": connections,
        "searched": merge.searched,  # type: ignore[attr-defined]
        "verified": merge.verified,  # type: ignore[attr-defined]
        "records": records,
    }


def member_main(args: argparse.Namespace) -> int:
    from robotd.log import configure_logging

    with open(args.log, "w") as log:
        configure_logging("info", "console", stream=log)
        robot = parse_config(json.loads(Path(args.config).read_text()), args.config, environ={})
        data = np.load(args.map)
        m = GridMap(data["codes"], float(data["res"]), tuple(data["origin"]), tuple(data["center"]))
        m = GridMap(m.codes, m.resolution, m.origin, m.center, 0.0, robot.name)
        report = asyncio.run(run_member(robot, m, Path(args.ready), Path(args.go)))
    Path(args.report).write_text(json.dumps(report))
    return 0


# --- the fleet --------------------------------------------------------------------------------


def agreement(reports: list[dict[str, Any]]) -> tuple[float | None, float | None]:
    """(first time some robot's merge in use covers everyone, first time after it every
    robot uses the same merge as r00 within AGREE_TOL), wall clock; None: never."""
    names = sorted(r["name"] for r in reports)
    ref = names[0]
    events = sorted((rec["t"], r["name"], rec["current"]) for r in reports for rec in r["records"])
    latest: dict[str, dict[str, float] | None] = dict.fromkeys(names)
    first_full = None
    for t, name, current in events:
        latest[name] = current
        full = [n for n, c in latest.items() if c is not None and len(c) == len(names) - 1]
        if full and first_full is None:
            first_full = t
        base = latest[ref]
        if len(full) < len(names) or base is None:
            continue
        if all(same_merge(n, latest[n], ref, base) for n in names if n != ref):
            return first_full, t
    return first_full, None


def same_merge(
    name: str, theirs: dict[str, float] | None, ref: str, base: dict[str, float]
) -> bool:
    """Whether robot ``name``'s merge is r00's (``base``) brought into its frame."""
    want = in_our_frame(name, ref, base)
    return (
        theirs is not None
        and want is not None
        and theirs.keys() == want.keys()
        and all(abs(wrap_angle(theirs[k] - v)) <= AGREE_TOL for k, v in want.items())
    )


def router_main(args: argparse.Namespace) -> int:
    """A Zenoh router for client mode, in its own process: its CPU over the window."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    Path(args.ready).touch()
    start_at, end_at = window_of(Path(args.go))
    time.sleep(max(0.0, start_at - time.time()))
    own0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.time()
    time.sleep(max(0.0, end_at - time.time()))
    own1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.time()
    cpu = (own1.ru_utime + own1.ru_stime) - (own0.ru_utime + own0.ru_stime)
    clients = len(list(session.info.peers_zid()))
    Path(args.report).write_text(json.dumps({"cpu_pct": 100.0 * cpu / (t1 - t0), "zids": clients}))
    session.close()  # type: ignore[no-untyped-call]  # zenoh's stubs leave close() untyped
    return 0


def net_section(
    transport: str, mode: str, names: list[str], ports: list[int], k: int, key: Path, router: str
) -> dict[str, Any]:
    """Robot ``k``'s ``net``: TCP with every peer's address; Zenoh in peer mode listening on
    its port and dialling r00's (gossip finds the rest), or in client mode on the router."""
    name = names[k]
    if transport == "tcp":
        addresses = zip(names, ports[: len(names)], strict=True)
        peers = [{"name": o, "host": "127.0.0.1", "port": p} for o, p in addresses if o != name]
        return {
            "listen_host": "127.0.0.1",
            "listen_port": ports[k],
            "peers": peers,
            "key_file": str(key),
        }
    zenoh: dict[str, Any] = {"mode": mode, "allow": ["r*"], "scouting": False}
    if mode == "client":
        zenoh["connect"] = [router]
    else:
        zenoh["listen"] = [f"tcp/127.0.0.1:{ports[k]}"]
        zenoh["connect"] = [] if k == 0 else [f"tcp/127.0.0.1:{ports[0]}"]
    return {"transport": "zenoh", "zenoh": zenoh, "key_file": str(key)}


def run_fleet(
    n: int, duration: float, out: Path, share: bool, transport: str = "tcp", mode: str = "peer"
) -> dict[str, Any]:
    from robotd.merge.synthetic import fleet_maps

    shutil.rmtree(out, ignore_errors=True)  # fresh state dirs: no merge restored
    out.mkdir(parents=True)
    maps, _ = fleet_maps(n, seed=n)
    names = [m.name for m in maps]
    ports = free_ports(n + 1)
    router = f"tcp/127.0.0.1:{ports[n]}"
    key = out / "fleet.key"
    key.write_bytes(os.urandom(32))
    key.chmod(0o600)
    go = out / "go.json"
    go.unlink(missing_ok=True)
    procs = []
    routed = transport == "zenoh" and mode == "client"
    if routed:
        argv = [sys.executable, __file__, "router", "--listen", router, "--go", str(go)]
        argv += ["--ready", str(out / "router.ready"), "--report", str(out / "router.json")]
        (out / "router.ready").unlink(missing_ok=True)
        router_proc = subprocess.Popen(argv)
        while not (out / "router.ready").exists():
            if router_proc.poll() is not None:
                raise SystemExit("the router did not come up")
            time.sleep(0.1)
    for k, m in enumerate(maps):
        name = names[k]
        config = {
            "name": name,
            "state_dir": str(out / name),
            "pipeline": [],
            "net": net_section(transport, mode, names, ports, k, key, router),
            "merge": {"share": share},
        }
        (out / f"{name}.json").write_text(json.dumps(config))
        np.savez(
            out / f"{name}.npz", codes=m.codes, res=m.resolution, origin=m.origin, center=m.center
        )
        files = {x: str(out / f"{name}.{x}") for x in ("json", "npz", "report.json", "log")}
        argv = [sys.executable, __file__, "member", "--config", files["json"]]
        argv += ["--map", files["npz"], "--report", files["report.json"], "--log", files["log"]]
        argv += ["--ready", str(out / f"{name}.ready"), "--go", str(go)]
        (out / f"{name}.ready").unlink(missing_ok=True)
        procs.append(subprocess.Popen(argv))
    t0 = time.time()
    while not all((out / f"{name}.ready").exists() for name in names):
        if any(p.poll() is not None for p in procs) or time.time() - t0 > BOOT_LIMIT_S:
            for p in procs:
                p.kill()
            raise SystemExit(f"members did not come up (logs in {out})")
        time.sleep(0.2)
    boot_s = time.time() - t0
    start_at = time.time() + 1.0
    # Whole or not at all: a member polling for the file must never read it empty.
    write_atomic(go, json.dumps([start_at, start_at + duration]).encode(), durable=False)
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"members failed: {codes} (logs in {out})")
    reports = [json.loads((out / f"{name}.report.json").read_text()) for name in names]
    s = {**summarize(n, reports, start_at, share), "boot_s": boot_s}
    s["transport"] = transport if transport == "tcp" else f"zenoh-{mode}"
    if routed:
        router_proc.wait()
        s["router"] = json.loads((out / "router.json").read_text())
    return s


def summarize(
    n: int, reports: list[dict[str, Any]], start_at: float, share: bool
) -> dict[str, Any]:
    cpu = [100.0 * r["cpu_s"] / r["window_s"] for r in reports]
    sent = [r["bytes_out"] / r["window_s"] for r in reports]
    got = [r["bytes_in"] / r["window_s"] for r in reports]
    search_ms = [
        x["ms"] for r in reports for x in r["records"] if not x["order"].startswith("shared")
    ]
    verify_ms = [x["ms"] for r in reports for x in r["records"] if x["order"].startswith("shared")]
    first_full, agreed = agreement(reports)
    ref = min(reports, key=lambda r: r["name"])
    times = [x["t"] for x in ref["records"]]
    cycle = statistics.median(np.diff(times)) if len(times) > 2 else float("nan")
    return {
        "n": n,
        "share": share,
        "cpu_pct": (statistics.median(cpu), max(cpu)),
        "sent_Bps": (statistics.median(sent), max(sent)),
        "received_Bps": (statistics.median(got), max(got)),
        "connections": statistics.median(r["connections"] for r in reports),
        "search_ms": statistics.median(search_ms) if search_ms else float("nan"),
        "verify_ms": statistics.median(verify_ms) if verify_ms else float("nan"),
        "searched": sum(r["searched"] for r in reports),
        "verified": sum(r["verified"] for r in reports),
        "first_full_s": None if first_full is None else first_full - start_at,
        "agreed_after_s": None if agreed is None or first_full is None else agreed - first_full,
        "r00_cycle_s": cycle,
    }


def show(s: dict[str, Any]) -> str:
    def f(x: float | None, spec: str = ".1f") -> str:
        return "never" if x is None else format(x, spec)

    agreed = s["agreed_after_s"]
    cycles = None if agreed is None else agreed / s["r00_cycle_s"]
    router = s.get("router")
    routed = "" if router is None else f" router cpu {router['cpu_pct']:.1f}%"
    return (
        f"{s['transport']:>12} N={s['n']:>2} share={'on ' if s['share'] else 'off'} "
        f"cpu/robot {s['cpu_pct'][0]:5.1f}% (max {s['cpu_pct'][1]:5.1f}) "
        f"sent {s['sent_Bps'][0] / 1000:6.1f} kB/s (max {s['sent_Bps'][1] / 1000:6.1f}) "
        f"recv {s['received_Bps'][0] / 1000:6.1f} kB/s conns {s['connections']:.0f}{routed} | "
        f"search {s['search_ms']:6.1f} ms verify {s['verify_ms']:5.1f} ms "
        f"cycles searched {s['searched']} verified {s['verified']} | "
        f"full merge at {f(s['first_full_s'])} s, all agree {f(agreed)} s later "
        f"({f(cycles)} r00 cycles of {s['r00_cycle_s']:.2f} s)"
    )


def merge_costs(sizes: list[int], repeats: int) -> None:
    """The merge alone, in this process (no fleet around it): search and verification of
    n maps, medians over ``repeats``, with the pairs searched and verified; and the search
    without the local-rivals check, the two taking turns."""
    from dataclasses import replace

    from robotd.merge.params import MergeParams
    from robotd.merge.synthetic import fleet_maps
    from robotd.merge.verify import merge, verify_merge, warm_up

    params = MergeParams()
    no_local = replace(params, local_rivals=False)
    warm_up(params)
    for n in sizes:
        maps, _ = fleet_maps(n, seed=n)
        search, verify, search_no_local = [], [], []
        for _ in range(repeats):
            out = merge(maps, params)
            search.append(out.compute_ms)
            verify.append(verify_merge(maps, out.rotations, params).compute_ms)
            search_no_local.append(merge(maps, no_local).compute_ms)
        print(
            f"merge N={n:>2}: search {statistics.median(search):6.1f} ms "
            f"(without local rivals {statistics.median(search_no_local):6.1f}) "
            f"verify {statistics.median(verify):5.1f} ms accepted={out.accepted} | pairs "
            f"searched {out.scores['searched']:.0f} verified {out.scores['verified']:.0f} "
            f"(all pairs: {n * (n - 1) // 2})",
            flush=True,
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd")
    member = sub.add_parser("member")
    for opt in ("--config", "--map", "--report", "--log", "--ready", "--go"):
        member.add_argument(opt, required=True)
    router = sub.add_parser("router")
    for opt in ("--listen", "--report", "--ready", "--go"):
        router.add_argument(opt, required=True)
    parser.add_argument("--sizes", type=int, nargs="*", default=[3, 8, 16])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--compare", type=int, nargs="*", default=[8])
    parser.add_argument("--transports", nargs="+", default=["tcp", "zenoh"])
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer")
    parser.add_argument("--out", type=Path, default=Path("/tmp/fleet-bench"))
    parser.add_argument("--merge-sizes", type=int, nargs="*", default=[3, 4, 8, 16, 32])
    parser.add_argument("--merge-repeats", type=int, default=7)
    args = parser.parse_args()
    if args.cmd == "member":
        return member_main(args)
    if args.cmd == "router":
        return router_main(args)
    print(f"load before: {os.getloadavg()}", flush=True)
    merge_costs(args.merge_sizes, args.merge_repeats)
    results = []
    for n in args.sizes:
        for transport in args.transports:
            for share in (True, False) if n in args.compare else (True,):
                tag = f"{transport}-n{n}-{'share' if share else 'alone'}"
                s = run_fleet(n, args.duration, args.out / tag, share, transport, args.zenoh_mode)
                results.append(s)
                up = f"(up in {s['boot_s']:.0f} s)"
                print(show(s), up, f"load {os.getloadavg()[0]:.2f}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
