"""``robotd slam --log FILE --out DIR``: run the filter over a CARMEN log.

Writes ``DIR/map.pgm`` + ``DIR/map.yaml`` (map_server), ``DIR/trajectory.txt`` (the best
particle's path at every processed scan, ``timestamp x y theta``), ``DIR/map.png`` (map and
path) and ``DIR/summary.json`` (scans, ms per processed scan, peak RSS). Parameters other
than ``--particles``/``--seed`` are set with ``--param name=value`` using slam_gmapping's
names (e.g. ``--param maxUrange=49.9``). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, TextIO


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", type=Path, required=True, help="CARMEN log (.log, .clf, .gz)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--particles", type=int, default=None, help="number of particles")
    parser.add_argument("--seed", type=int, default=None, help="random seed")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="any slam_gmapping parameter of the slam config section (repeatable)",
    )
    parser.add_argument(
        "--laser-offset",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="laser position on the robot in metres (default 0 0: poses are laser poses)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _slam_config(args: argparse.Namespace) -> Any:
    import yaml
    from pydantic import ValidationError

    from robotd.slam.config import SlamConfig

    values: dict[str, Any] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        values[name.strip()] = yaml.safe_load(value)
    if args.particles is not None:
        values["particles"] = args.particles
    if args.seed is not None:
        values["seed"] = args.seed
    try:
        return SlamConfig(**values)
    except ValidationError as exc:
        raise ValueError("; ".join(f"{e['loc'][0]}: {e['msg']}" for e in exc.errors())) from None


class Progress:
    """A one-line progress bar on a terminal stream, redrawn at most 5 times a second."""

    def __init__(self, total: int, stream: TextIO, enabled: bool = True) -> None:
        self.total, self.stream, self.enabled = max(total, 1), stream, enabled
        self._last = 0.0

    def update(self, done: int, note: str, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < 0.2):
            return
        self._last = now
        frac = min(done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r[{bar:<30}] {done}/{self.total} {note}  ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from robotd.slam.carmen import CarmenLog, LaserReading, count_scans
    from robotd.slam.mapio import write_map, write_png
    from robotd.slam.rbpf import Rbpf, map_along_path

    try:
        cfg = _slam_config(args)
    except ValueError as exc:
        print(f"robotd slam: {exc}", file=sys.stderr)
        return 2
    if not args.log.is_file():
        print(f"robotd slam: no such log: {args.log}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    total = count_scans(args.log)
    progress = Progress(total, sys.stderr, not args.no_progress)
    # Endpoint maps and the trajectory tree; the map is made once, at the end.
    slam = Rbpf(cfg, laser=tuple(args.laser_offset), keep_history=True, generate_map=False)
    processed_scans: list[tuple[Any, Any]] = []
    log = CarmenLog(args.log)
    scans = 0
    strayed = 0
    busy = 0.0
    for reading in log:
        if not isinstance(reading, LaserReading):
            continue
        t0 = time.perf_counter()
        info = slam.process(reading.stamp, reading.odom, reading.angles, reading.ranges)
        busy += time.perf_counter() - t0
        if info.processed:
            processed_scans.append((reading.angles, reading.ranges))
            strayed += info.strayed > 0
        scans += 1
        ms = 1000.0 * busy / max(slam.processed, 1)
        progress.update(scans, f"{ms:.0f} ms/scan neff {info.neff:.1f}")
    progress.update(scans, f"{1000.0 * busy / max(slam.processed, 1):.0f} ms/scan", force=True)
    progress.close()
    if slam.processed == 0:
        print(f"robotd slam: no laser scans in {args.log}", file=sys.stderr)
        return 1
    stamps, path = slam.trajectory()
    with (args.out / "trajectory.txt").open("w") as f:
        for t, (x, y, th) in zip(stamps, path, strict=True):
            f.write(f"{t:.6f} {x:.6f} {y:.6f} {th:.6f}\n")
    grid = map_along_path(cfg, slam.laser, path, processed_scans)
    write_map(grid, args.out / "map")
    write_png(grid, np.asarray(path), args.out / "map.png")
    summary = {
        "log": str(args.log),
        "scans": scans,
        "processed": slam.processed,
        "resamples": slam.resamples,
        "strayed_updates": strayed,
        "particles": cfg.particles,
        "seed": cfg.seed,
        "ms_per_processed_scan": 1000.0 * busy / slam.processed,
        "wall_s": busy,
        "peak_rss_mb": peak_rss_mb(),
        "bad_lines": log.bad_lines,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"{slam.processed} of {scans} scans processed, {summary['ms_per_processed_scan']:.1f} ms"
        f" per processed scan, peak RSS {summary['peak_rss_mb']:.0f} MB -> {args.out}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="robotd slam", description=__doc__)
    configure_parser(_parser)
    raise SystemExit(main(_parser.parse_args()))
