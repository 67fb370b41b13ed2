"""Revolutions out of the RPLidar's sample stream, and a revolution as a ``Scan`` in base_link.

The lidar measures clockwise, ROS-style consumers want counter-clockwise, so angles are
negated and the mounting yaw added (docs/protocols.md §1.8).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from robotd.arrays import BoolArray, FloatArray
from robotd.drivers.rplidar.protocol import Samples
from robotd.messages import Scan


@dataclass(frozen=True, eq=False)
class Revolution:
    """Samples of one turn: from an S=1 sample up to (not including) the next, or to where
    the angle crossed 0° again; ``stamp`` is when the first one arrived, ``scan_time`` the
    time to the next revolution's first sample (interpolated by sample index for a turn
    split out of a longer run)."""

    stamp: float
    scan_time: float
    samples: Samples


def concat(parts: list[Samples]) -> Samples:
    if len(parts) == 1:
        return parts[0]
    return Samples(
        np.concatenate([p.start for p in parts]),
        np.concatenate([p.quality for p in parts]),
        np.concatenate([p.angle_deg for p in parts]),
        np.concatenate([p.distance_mm for p in parts]),
    )


def turn_starts(angle_deg: FloatArray, min_turn_deg: float = 180.0) -> list[int]:
    """Where the angle crosses 0° going forward after at least ``min_turn_deg`` of sweep
    since the start (or the last crossing): the starts of further turns in samples that
    should hold one. Only samples in sequence with a neighbour count (:func:`in_sequence`),
    so bogus angles after line noise do not fake a crossing."""
    idx = np.flatnonzero(in_sequence(angle_deg))
    if idx.shape[0] < 2:
        return []
    a = angle_deg[idx]
    raw = np.diff(a)
    step = (raw + 180.0) % 360.0 - 180.0
    swept = np.concatenate(([0.0], np.cumsum(step)))
    out: list[int] = []
    base = 0.0
    for c in (np.flatnonzero((raw < 0.0) & (step > 0.0)) + 1).tolist():
        if swept[c] - base >= min_turn_deg:
            out.append(int(idx[c]))
            base = float(swept[c])
    return out


def plausible_starts(samples: Samples) -> list[int]:
    """Indices of S=1 samples whose angle follows on from a neighbour's: an S flag on a
    bogus sample (a misaligned decode after line noise) is no revolution start. A flag at
    either end of the batch has one neighbour here, and is trusted."""
    cuts = np.flatnonzero(samples.start)
    if not cuts.shape[0]:
        return []
    ok = in_sequence(samples.angle_deg)
    last = len(samples) - 1
    return [c for c in cuts.tolist() if c in (0, last) or ok[c]]


@dataclass
class RevolutionAssembler:
    """Cuts the sample stream into revolutions at S=1 (§1.8), as the SDK's grab does,
    without judging a revolution by its length: an A1's motor speed drifts with its battery
    (a slower motor makes longer revolutions at the same sample rate), the first revolution
    after a start is partial, and a spurious S flag splits a revolution into two shorter
    ones, which are all true data and published.

    Samples before the first S=1 are dropped (a partial revolution without its start). A
    revolution that holds more than one turn (an S flag lost to line noise) is split where
    its angle crosses 0° again (:func:`turn_starts`), so both turns are published; so is a
    stream whose S flags stop coming, every ``max_samples``. Dropped and counted: a turn
    with fewer than ``min_samples`` or more than ``max_samples``, and one whose angles are
    mostly out of sequence (line noise decoded as samples, not a turn).
    """

    MIN_IN_SEQUENCE = 0.5
    min_samples: int = 16
    max_samples: int = 8192
    revolutions: int = 0
    dropped: int = 0
    split: int = 0
    """Turns recovered from revolutions that held more than one (a lost S flag)."""
    _parts: list[Samples] = field(default_factory=list)
    _count: int = 0
    _stamp: float | None = None

    def feed(self, samples: Samples, t: float) -> list[Revolution]:
        out: list[Revolution] = []
        prev = 0
        for cut in (*plausible_starts(samples), len(samples)):
            piece = samples[prev:cut]
            if self._stamp is not None and len(piece):
                self._parts.append(piece)
                self._count += len(piece)
            if cut < len(samples):
                if self._stamp is not None and self._parts:
                    out += self._finish(concat(self._parts), self._stamp, t)
                self._stamp = t
                self._parts, self._count = [], 0
            prev = cut
        if self._stamp is not None and self._count > self.max_samples:
            out += self._overflow(t)
        return out

    def _overflow(self, t: float) -> list[Revolution]:
        """No S flag for ``max_samples``: publish the turns found, keep the last one open."""
        assert self._stamp is not None
        merged = concat(self._parts)
        starts = turn_starts(merged.angle_deg)
        if not starts:
            self.dropped += 1
            self._stamp, self._parts, self._count = None, [], 0
            return []
        keep, n = starts[-1], len(merged)
        at = self._stamp + (t - self._stamp) * keep / n
        out = self._finish(merged[:keep], self._stamp, at)
        self._stamp, self._parts, self._count = at, [merged[keep:]], n - keep
        return out

    def _finish(self, samples: Samples, stamp: float, end: float) -> list[Revolution]:
        """The turns in ``samples``, stamped from ``stamp`` to ``end`` by sample index."""
        n = len(samples)
        bounds = [0, *turn_starts(samples.angle_deg), n]
        self.split += len(bounds) - 2
        out = []
        for a, b in itertools.pairwise(bounds):
            turn = samples[a:b]
            if not self.min_samples <= b - a <= self.max_samples or (
                np.count_nonzero(in_sequence(turn.angle_deg)) < self.MIN_IN_SEQUENCE * (b - a)
            ):
                self.dropped += 1
                continue
            self.revolutions += 1
            span = end - stamp
            out.append(Revolution(stamp + span * a / n, span * (b - a) / n, turn))
        return out

    def reset(self) -> None:
        self._stamp, self._parts, self._count = None, [], 0


def in_sequence(angle_deg: FloatArray, max_step_deg: float = 10.0) -> BoolArray:
    """True for samples whose angle follows on from a neighbour's in measurement order.

    The SDK's resync rule checks only 3 bits per sample, so a misaligned read after line
    noise yields a few bogus samples with random angles; real samples sit within a few
    degrees of both neighbours (express-scan compensation can step back up to 8°).
    """
    ok = np.zeros(angle_deg.shape[0], dtype=np.bool_)
    if angle_deg.shape[0] >= 2:
        step = np.abs((np.diff(angle_deg) + 180.0) % 360.0 - 180.0) < max_step_deg
        ok[1:] |= step
        ok[:-1] |= step
    return ok


def revolution_to_scan(
    rev: Revolution,
    mount_yaw_deg: float,
    range_min: float,
    range_max: float,
    mount_x: float = 0.0,
    mount_y: float = 0.0,
    plausible: BoolArray | None = None,
) -> Scan:
    """A revolution as a ``Scan`` in base_link: counter-clockwise radians sorted in
    [-π, π), metres, ``valid`` False for distance 0 or outside [range_min, range_max].

    The lidar measures clockwise from its 0° mark; base_link angles are counter-clockwise,
    so the angle is negated and the mounting yaw added. A lidar mounted off the base's
    centre (``mount_x``, ``mount_y``) has its returns re-expressed as range and bearing
    from the base_link origin, so ``Scan.points()`` are exact; the validity test applies to
    the range the lidar measured. ``plausible`` (e.g. :func:`in_sequence`) marks further
    samples invalid.
    """
    s = rev.samples
    lidar_angles = np.deg2rad(mount_yaw_deg - s.angle_deg)
    lidar_ranges = s.distance_mm / 1000.0
    valid = (s.distance_mm > 0.0) & (lidar_ranges >= range_min) & (lidar_ranges <= range_max)
    if plausible is not None:
        valid &= plausible
    if mount_x or mount_y:
        px = mount_x + lidar_ranges * np.cos(lidar_angles)
        py = mount_y + lidar_ranges * np.sin(lidar_angles)
        angles, ranges = np.arctan2(py, px), np.hypot(px, py)
    else:
        angles, ranges = lidar_angles, lidar_ranges
    angles = (angles + math.pi) % (2.0 * math.pi) - math.pi
    order = np.argsort(angles, kind="stable")
    return Scan(
        stamp=rev.stamp,
        angles=angles[order],
        ranges=ranges[order],
        valid=valid[order],
        quality=s.quality[order],
        range_min=range_min,
        range_max=range_max,
        scan_time=rev.scan_time,
    )
