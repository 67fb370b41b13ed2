"""Peer wire benchmark: encode + decode of a state with a 400×400 map, and bytes per cycle.

Run: ``/work/venv/bin/python bench/net.py [--repeats N]``

Prints medians over repeats (the machine is shared and noisy: read ratios and orders of
magnitude, not the last digit). Target (issue 6): encode + decode under 5 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.frames import Pose2D
from robotd.messages import Int8Array, MergeResult, OccupancyGrid
from robotd.net.wire import (
    CompressedMap,
    InboundSession,
    Limits,
    OutboundSession,
    State,
    compress_map,
)

KEY = os.urandom(32)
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--size", type=int, default=400)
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
        enc, dec, size = round_trips(limits, lambda lv=level: compress_map(grid, lv), args.repeats)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
