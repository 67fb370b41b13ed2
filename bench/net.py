"""Peer wire benchmark: encode + decode of a state with a 400×400 map, bytes per cycle,
and how fast a peer reconnects while 100 hostile clients hammer the port.

Run: ``.venv/bin/python bench/net.py [--repeats N] [--flood-repeats N]`` (0: skip the flood)

Prints medians over repeats (the machine is shared and noisy: read ratios and orders of
magnitude, not the last digit). Targets: encode + decode under 5 ms (issue 6); a configured
peer reconnects within 2 s while 100 hostile clients hammer its port (issue 14).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import functools
import math
import os
import resource
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.arrays import Int8Array
from robotd.bus import Bus
from robotd.config import parse_config
from robotd.frames import Pose2D
from robotd.messages import PEER_STATE, MergeResult, OccupancyGrid
from robotd.net.peers_plugin import PeersPlugin
from robotd.net.wire.base import Limits
from robotd.net.wire.peer_bodies import CompressedMap, State, compress_map
from robotd.net.wire.sessions import InboundSession, OutboundSession
from robotd.plugins import PluginContext

ROOT = Path(__file__).resolve().parents[1]
KEY = os.urandom(32)
WINDOW_S = 3.0
GIVE_UP_S = 60.0
PERIOD_S = 2.0
MSS_B = 1448
HEADER_B = 52  # IPv4 20 + TCP 20 + timestamps 12


def on_the_wire(payload: int) -> int:
    """Payload plus IP/TCP headers, both directions (data segments and their ACKs)."""
    segments = -(-payload // MSS_B)
    acks = -(-segments // 2)
    return payload + (segments + acks) * HEADER_B


def realistic_grid(size: int = 400, seed: int = 0) -> Int8Array:
    """A gmapping-like map at 5 cm: unknown outside, a free room seen from a circle about
    the centre, 2-cell walls, pillars and chair legs, with uncertain (1..99) cells along
    the edges of what was seen and a sprinkle of noise."""
    rng = np.random.default_rng(seed)
    g = np.full((size, size), -1, dtype=np.int8)
    yy, xx = np.mgrid[:size, :size]
    c = size / 2
    seen = np.hypot(yy - c, xx - c) < size * 0.42
    seen &= rng.random((size, size)) < 0.995  # a few holes the lidar missed
    g[seen] = 0
    lo, hi = int(size * 0.12), int(size * 0.88)
    for wall in (
        (slice(lo, lo + 2), slice(lo, hi)),
        (slice(hi - 2, hi), slice(lo, hi)),
        (slice(lo, hi), slice(lo, lo + 2)),
        (slice(lo, hi), slice(hi - 2, hi)),
    ):
        g[wall] = 100
    g[~seen & (g == 100)] = -1
    for px, py, r in ((0.35, 0.4, 6), (0.65, 0.6, 6), (0.5, 0.3, 2), (0.52, 0.3, 2)):
        g[np.hypot(yy - py * size, xx - px * size) < r] = 100
    edge = seen & ~np.roll(seen, 1, 0) | seen & ~np.roll(seen, 1, 1)
    g[edge] = rng.integers(1, 100, int(edge.sum()), dtype=np.int8)
    noise = seen & (rng.random((size, size)) < 0.01)
    g[noise] = rng.integers(1, 60, int(noise.sum()), dtype=np.int8)
    return g


def round_trips(
    limits: Limits, body: Callable[[], State | CompressedMap | MergeResult], repeats: int
) -> tuple[float, float, int]:
    """Median encode and decode times (ms) of one message and its frame size.

    Encode = build the body (compressing a map) + seal; decode = frame, authenticate,
    parse, inflate and validate, as the receiving plugin does. Each repeat seals a new frame
    (a frame cannot be fed twice: that is a replay).
    """
    inbound = InboundSession(KEY, "lyon", frozenset({"nevers"}), os.urandom(16), limits)
    outbound = OutboundSession(KEY, "nevers", "lyon", os.urandom(16), limits)
    hello = outbound.feed(inbound.challenge())
    assert hello is not None
    inbound.feed(hello)
    enc, dec, size = [], [], 0
    for _ in range(repeats + 1):  # the first round warms caches up and is not counted
        t0 = time.perf_counter()
        frame = outbound.seal(body())
        t1 = time.perf_counter()
        (env,) = inbound.feed(frame)
        t2 = time.perf_counter()
        enc.append(t1 - t0)
        dec.append(t2 - t1)
        size = len(frame)
    assert env.counter == repeats + 1
    return statistics.median(enc[1:]) * 1e3, statistics.median(dec[1:]) * 1e3, size


# --- reconnecting under a flood ----------------------------------------------------------------


class Lines:
    """A plugin logger that counts what it is asked to write, by level."""

    def __init__(self) -> None:
        self.count: dict[str, int] = {}

    def __getattr__(self, level: str) -> Callable[..., None]:
        def log(event: str, **_: Any) -> None:
            self.count[level] = self.count.get(level, 0) + 1

        return log


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Pair:
    """lyon listening, nevers dialling it, both with the shipped net defaults."""

    def __init__(self, workdir: Path) -> None:
        self.key = workdir / "fleet.key"
        self.key.write_bytes(KEY)
        self.key.chmod(0o600)
        self.ports = {"lyon": free_port(), "nevers": free_port()}
        self.workdir = workdir
        self.threads = concurrent.futures.ThreadPoolExecutor(2)

    def start(self, name: str, log: Any) -> tuple[Bus, PeersPlugin, asyncio.Task[None]]:
        other = "nevers" if name == "lyon" else "lyon"
        robot = parse_config(
            {
                "name": name,
                "state_dir": str(self.workdir / name),
                "net": {
                    "listen_host": "127.0.0.1",
                    "listen_port": self.ports[name],
                    "key_file": str(self.key),
                    "peers": [{"name": other, "host": "127.0.0.1", "port": self.ports[other]}],
                },
            },
            environ={},
        )
        bus, plugin = Bus(), PeersPlugin(robot)
        ctx = PluginContext(name, bus, robot, log, self.threads, lambda: self.threads)
        return bus, plugin, asyncio.create_task(plugin.run(ctx), name=f"bench.{name}")


async def connected(bus: Bus, peer: str, state: bool) -> None:
    with bus.subscribe(PEER_STATE, "queue", 64, replay_latest=True) as sub:
        async for st in sub:
            if st.name == peer and st.connected == state:
                return


async def flood_shape(
    pair: Pair, clients: int, sources: int, first: int, repeats: int
) -> dict[str, Any]:
    """Reconnect times of nevers to lyon (s) while ``clients`` hostile clients from
    ``sources`` addresses (127.0.0.FIRST and up) hammer lyon's port from another process;
    lyon's CPU share and refusals per second over WINDOW_S of flood before that."""
    lines = Lines()
    bus, lyon, lyon_task = pair.start("lyon", lines)
    await lyon.listening.wait()
    flood = None
    if clients:
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.net.support_flood", str(pair.ports["lyon"]),
            "--clients", str(clients), "--sources", str(sources), "--first", str(first),
            cwd=ROOT, stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        await asyncio.sleep(1.0)  # the flood is on
    usage0, refused0 = resource.getrusage(resource.RUSAGE_SELF), lyon.rejected.total()
    t0 = time.monotonic()
    await asyncio.sleep(WINDOW_S)
    usage1, refused1 = resource.getrusage(resource.RUSAGE_SELF), lyon.rejected.total()
    wall = time.monotonic() - t0
    cpu = usage1.ru_utime + usage1.ru_stime - usage0.ru_utime - usage0.ru_stime
    times: list[float] = []
    for _ in range(repeats):
        start = time.monotonic()
        _, _, nevers_task = pair.start("nevers", Lines())
        try:
            async with asyncio.timeout(GIVE_UP_S):
                await connected(bus, "nevers", True)
            times.append(time.monotonic() - start)
        except TimeoutError:
            times.append(math.inf)
        nevers_task.cancel()
        await asyncio.gather(nevers_task, return_exceptions=True)
        if math.isfinite(times[-1]):
            await connected(bus, "nevers", False)
    if flood is not None:
        assert flood.stdin is not None
        flood.stdin.close()
        await flood.wait()
    lyon_task.cancel()
    await asyncio.gather(lyon_task, return_exceptions=True)
    return {
        "times": times,
        "refused_per_s": (refused1 - refused0) / wall,
        "cpu": cpu / wall,
        "warnings": lines.count.get("warning", 0),
    }


def reconnect_under_flood(repeats: int) -> None:
    print(f"\nreconnect under a flood: nevers dials lyon {repeats} times; 100 hostile clients")
    print("(tests/net/support_flood.py, own process) connect, say nothing, reconnect when closed;")
    print("lyon and nevers share one process and loop (a real peer runs on its own machine);")
    print(f"lyon's CPU and refusals over {WINDOW_S:g} s of flood; inf: not back in {GIVE_UP_S:g} s")
    print("  flood                             median s    max s  refused/s  lyon CPU  warnings")
    shapes = [
        ("none", 0, 1, 2, repeats),
        ("100 clients, 1 address", 100, 1, 2, repeats),
        ("100 clients, 100 addresses", 100, 100, 2, repeats),
        ("100 clients, the peer's address", 100, 1, 1, min(repeats, 3)),
    ]
    with tempfile.TemporaryDirectory(prefix="bench-net-") as tmp:
        pair = Pair(Path(tmp))
        for label, clients, sources, first, n in shapes:
            got = asyncio.run(flood_shape(pair, clients, sources, first, n))
            times = got["times"]
            print(
                f"  {label:33s} {statistics.median(times):8.3f} {max(times):8.3f} "
                f"{got['refused_per_s']:10.0f} {got['cpu']:9.0%} {got['warnings']:9d}"
            )
    print("warnings: one per reason and source address (64 at most, then 'other sources')")
    print("the peer's own address: strangers there cannot be told from it before its hello")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--size", type=int, default=400)
    parser.add_argument("--flood-repeats", type=int, default=10)
    args = parser.parse_args()
    limits = Limits()
    grid = OccupancyGrid(0.0, 0.05, Pose2D(-10.0, -10.0, 0.0), realistic_grid(args.size), 7)
    state = State(42, (1.25, -0.5), Pose2D(2.0, 1.0, 0.3), Pose2D(2.5, 0.0, math.pi), 7)
    merge = MergeResult(
        0.0,
        True,
        {"auckland": 1.2, "lyon": -0.4},
        {"auckland": 0.61, "lyon": 0.58},
        "similarity",
        "nevers+lyon+auckland",
        812.0,
        {"auckland": 1.2, "lyon": -0.4},
        "lyon",
    )
    values, counts = np.unique(grid.data, return_counts=True)
    share = {int(v): c / grid.data.size for v, c in zip(values, counts, strict=True)}
    print(
        f"map {args.size}×{args.size} int8 ({grid.data.nbytes} B): unknown {share.get(-1, 0):.0%}, "
        f"free {share.get(0, 0):.0%}, occupied {share.get(100, 0):.1%}, "
        f"uncertain {1 - share.get(-1, 0) - share.get(0, 0) - share.get(100, 0):.1%}"
    )
    print(f"medians over {args.repeats} repeats; shared noisy machine, 2 cores\n")

    print("zlib level | map frame B | ratio | encode ms | decode ms | encode+decode ms")
    for level in (1, 6, 9):
        enc, dec, size = round_trips(
            limits, functools.partial(compress_map, grid, level), args.repeats
        )
        print(
            f"{level:10d} | {size:11d} | {grid.data.nbytes / size:5.1f} | {enc:9.2f} | "
            f"{dec:9.2f} | {enc + dec:8.2f}{'   (default)' if level == 6 else ''}"
        )
    enc, dec, state_size = round_trips(limits, lambda: state, args.repeats)
    print(f"\nstate frame: {state_size} B, encode {enc * 1e3:.0f} µs, decode {dec * 1e3:.0f} µs")
    enc, dec, merge_size = round_trips(limits, lambda: merge, args.repeats)
    print(f"merge frame: {merge_size} B, encode {enc * 1e3:.0f} µs, decode {dec * 1e3:.0f} µs")
    _, _, map_size = round_trips(limits, lambda: compress_map(grid, 6), 1)
    side = math.isqrt(limits.max_map_cells)
    big = OccupancyGrid(0.0, 0.05, Pose2D(), realistic_grid(side, 1), 1)
    enc, dec, big_size = round_trips(limits, lambda: compress_map(big, 6), 5)
    print(
        f"largest map accepted ({side}×{side}): frame {big_size} B, encode {enc:.1f} ms, "
        f"decode {dec:.1f} ms (why frames over 64 KiB are decoded in a worker thread)"
    )

    still = state_size
    with_merge = still + merge_size
    changed = with_merge + map_size
    print(f"\nbytes per {PERIOD_S:g} s cycle per peer (frame sizes measured above; IP+TCP")
    print(f"headers computed: {HEADER_B} B per segment of {MSS_B} B, one ACK per 2 segments)")
    print("  cycle                        payload B  with headers B   kbit/s")
    for label, n in (
        ("map unchanged, no new merge", still),
        ("map unchanged, new merge", with_merge),
        ("map changed, new merge", changed),
    ):
        wire_b = on_the_wire(n)
        print(f"  {label:28s} {n:9d} {wire_b:15d} {wire_b * 8 / PERIOD_S / 1e3:8.2f}")
    fleet = 3 * 2 * on_the_wire(changed) * 8 / PERIOD_S / 1e6
    print(
        f"worst case, 3 robots × 2 peers, the map changing every cycle: {fleet:.2f} Mbit/s "
        "on the shared WiFi (802.11 framing not included)"
    )
    if args.flood_repeats:
        reconnect_under_flood(args.flood_repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
