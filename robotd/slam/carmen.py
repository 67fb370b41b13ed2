"""CARMEN log reader: FLASER, ROBOTLASER1 and ODOM lines (plain or gzip-compressed).

FLASER carries no angles: CARMEN places beam k at -90 deg + k * res over a 180 deg field of
view, res = 180 / n deg for an even count n and 180 / (n - 1) deg for an odd one (see
shared/datasets/README.md: gmapping's own reader gets the even case wrong). ROBOTLASER1
gives start angle and resolution explicitly. The pose of a laser line is the laser's
odometry pose; ODOM lines carry the base's odometry. Malformed lines are counted and
skipped, never fatal.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from robotd.arrays import FloatArray


@dataclass(frozen=True, slots=True)
class LaserReading:
    """One scan: stamp (ipc timestamp), beam angles and ranges, and the odometry pose."""

    stamp: float
    angles: FloatArray
    ranges: FloatArray
    odom: FloatArray  # x, y, theta of the laser in the odometry frame


@dataclass(frozen=True, slots=True)
class OdomReading:
    stamp: float
    odom: FloatArray
    v: float
    omega: float


class CarmenError(ValueError):
    """A line that does not parse as its message type says."""


def flaser_angles(n: int) -> FloatArray:
    """CARMEN's FLASER beam layout: -90 deg + k * res over 180 deg."""
    res = math.pi / (n - 1 if n % 2 else n) if n > 1 else 0.0
    return np.asarray(-0.5 * math.pi + res * np.arange(n), dtype=np.float64)


def parse_flaser(tokens: list[str]) -> LaserReading:
    n = int(tokens[1])
    if n < 0 or len(tokens) < 2 + n + 7:
        raise CarmenError(f"FLASER with {n} readings has {len(tokens)} tokens")
    ranges = np.array(tokens[2 : 2 + n], dtype=np.float64)
    rest = tokens[2 + n :]
    odom = np.array(rest[3:6], dtype=np.float64)
    return LaserReading(float(rest[6]), flaser_angles(n), ranges, odom)


def parse_robotlaser1(tokens: list[str]) -> LaserReading:
    start, res = float(tokens[2]), float(tokens[4])
    n = int(tokens[8])
    m_at = 9 + n
    if n < 0 or len(tokens) <= m_at:
        raise CarmenError(f"ROBOTLASER1 with {n} readings has {len(tokens)} tokens")
    ranges = np.array(tokens[9:m_at], dtype=np.float64)
    m = int(tokens[m_at])
    rest = tokens[m_at + 1 + m :]
    if len(rest) < 12:
        raise CarmenError("ROBOTLASER1 line is truncated")
    odom = np.array(rest[0:3], dtype=np.float64)
    angles = np.asarray(start + res * np.arange(n), dtype=np.float64)
    return LaserReading(float(rest[11]), angles, ranges, odom)


def parse_odom(tokens: list[str]) -> OdomReading:
    if len(tokens) < 8:
        raise CarmenError("ODOM line is truncated")
    vals = [float(t) for t in tokens[1:8]]
    return OdomReading(vals[6], np.array(vals[0:3]), vals[3], vals[4])


PARSERS: dict[str, Callable[[list[str]], LaserReading | OdomReading]] = {
    "FLASER": parse_flaser,
    "ROBOTLASER1": parse_robotlaser1,
    "ODOM": parse_odom,
}


def _open(path: Path) -> IO[str]:
    with path.open("rb") as probe:
        gz = probe.read(2) == b"\x1f\x8b"
    if gz:
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return path.open("r", encoding="ascii", errors="replace")


@dataclass
class CarmenLog:
    """Iterate a log's readings in file order; ``bad_lines`` counts what was skipped."""

    path: Path
    bad_lines: int = 0

    def __iter__(self) -> Iterator[LaserReading | OdomReading]:
        with _open(self.path) as f:
            for line in f:
                tokens = line.split()
                if not tokens or tokens[0] not in PARSERS:
                    continue
                try:
                    reading = PARSERS[tokens[0]](tokens)
                except (ValueError, IndexError):
                    self.bad_lines += 1
                    continue
                if _finite(reading):
                    yield reading
                else:
                    self.bad_lines += 1

    def scans(self) -> Iterator[LaserReading]:
        for r in self:
            if isinstance(r, LaserReading):
                yield r


def _finite(r: LaserReading | OdomReading) -> bool:
    ok = bool(np.all(np.isfinite(r.odom))) and math.isfinite(r.stamp)
    if isinstance(r, LaserReading):
        ok = ok and bool(np.all(np.isfinite(r.angles)))
    return ok


def count_scans(path: Path) -> int:
    """Number of laser lines (for a progress bar), without parsing them."""
    with _open(path) as f:
        return sum(1 for line in f if line.startswith(("FLASER", "ROBOTLASER1")))
