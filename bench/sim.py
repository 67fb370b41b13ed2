"""Real-time factor of the simulated world with three robots.

Each robot gets what ``robotd sim`` will ask of it: base feedback at 50 Hz, a lidar
revolution at 5.5 Hz and a wheel command at 10 Hz (a circle-following law on the true pose,
so that the robots stay on their 1.5 m circle); the truth log is written as in a real run.
Simulated time runs as fast as the CPU
allows; the figures are CPU milliseconds per simulated second (lower is better, 1000 means
just real time on one core) and the real-time factor (simulated / wall seconds).

    .venv/bin/python bench/sim.py [--scene NAME[,NAME...]] [--robots N] [--seconds S] [--repeats R]

Several scenes (e.g. ``two_chairs_and_box,stadium``: straight walls against round ones) are
run interleaved, repeat by repeat, so their figures compare within one run.

The machine is shared by several engineers: figures vary run to run; medians are printed.
"""

from __future__ import annotations

import argparse
import heapq
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.sim.scene import load_scene
from robotd.sim.world import World

FEEDBACK_HZ = 50.0
COMMAND_HZ = 10.0


def run(scene_name: str, n: int, seconds: float, seed: int) -> dict[str, float]:
    scene = load_scene(scene_name)
    with tempfile.TemporaryDirectory() as tmp:
        world = World(scene, n, seed=seed, truth_path=Path(tmp) / "truth.jsonl")
        try:
            return drive(world, seconds)
        finally:
            world.close()


def drive(world: World, seconds: float) -> dict[str, float]:
    scene = world.scene
    n = len(world.names)
    lidars = [world.lidar(i) for i in range(n)]
    bases = [world.base(i) for i in range(n)]
    wheel_base = world.params.drive.wheel_base_m
    radius = scene.circle_radius_m
    # (time, kind, robot); robots' clocks are offset so that calls interleave.
    events: list[tuple[float, int, int]] = []
    for i in range(n):
        off = i * 0.0037
        events.append((off, 0, i))
        events.append((off, 1, i))
        events.append((off, 2, i))
    heapq.heapify(events)
    spent = {0: 0.0, 1: 0.0, 2: 0.0}
    calls = {0: 0, 1: 0, 2: 0}
    period = {0: 1.0 / COMMAND_HZ, 1: 1.0 / FEEDBACK_HZ, 2: 1.0 / lidars[0].scan_rate_hz}
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while events:
        t, kind, i = heapq.heappop(events)
        if t > seconds:
            break
        c0 = time.process_time()
        if kind == 0:
            pose = world.pose(i)
            d = math.hypot(pose.x - scene.center[0], pose.y - scene.center[1])
            v = 0.2
            omega = v / radius - 1.5 * (radius - d) * v
            half = omega * wheel_base / 2
            bases[i].command(t, (v - half) * 1000, (v + half) * 1000)
        elif kind == 1:
            bases[i].feedback(t)
        else:
            lidars[i].revolution(t)
        spent[kind] += time.process_time() - c0
        calls[kind] += 1
        heapq.heappush(events, (t + period[kind], kind, i))
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    return {
        "cpu_ms_per_sim_s": 1000.0 * cpu / seconds,
        "rtf": seconds / wall,
        "command_ms_per_sim_s": 1000.0 * spent[0] / seconds,
        "feedback_ms_per_sim_s": 1000.0 * spent[1] / seconds,
        "lidar_ms_per_sim_s": 1000.0 * spent[2] / seconds,
        "us_per_revolution": 1e6 * spent[2] / max(1, calls[2]),
        "us_per_feedback": 1e6 * spent[1] / max(1, calls[1]),
        "collisions": float(len(world.collisions)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="two_chairs_and_box")
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    scenes = args.scene.split(",")
    c0 = time.perf_counter()
    run(scenes[0], args.robots, 1.0, seed=0)  # numba load/compile and first calls
    warm = time.perf_counter() - c0
    print(f"warm-up (numba cache load or compile + 1 s simulated): {warm:.2f} s")
    results: dict[str, list[dict[str, float]]] = {name: [] for name in scenes}
    for k in range(args.repeats):
        for name in scenes:
            results[name].append(run(name, args.robots, args.seconds, seed=k))
    for name, runs in results.items():
        print(
            f"scene {name}, {args.robots} robots, {args.seconds:.0f} simulated s x "
            f"{args.repeats} runs (medians; shared machine, expect noise)"
        )
        for key in runs[0]:
            values = [r[key] for r in runs]
            med = statistics.median(values)
            print(
                f"  {key:24s} median {med:10.2f}   min {min(values):10.2f}   "
                f"max {max(values):10.2f}"
            )


if __name__ == "__main__":
    main()
