"""Revolutions out of the RPLidar's sample stream, and a revolution as a ``Scan`` in base_link.

The lidar measures clockwise, ROS-style consumers want counter-clockwise, so angles are
negated and the mounting yaw added (docs/protocols.md §1.8).
"""

from __future__ import annotations

import collections
import math
import statistics
from dataclasses import dataclass, field

import numpy as np

from robotd.drivers.rplidar.protocol import BoolArray, F64Array, Samples
from robotd.messages import Scan


@dataclass(frozen=True, eq=False)
class Revolution:
    """Samples from one S=1 sample up to (not including) the next; ``stamp`` is when the
    first one arrived, ``scan_time`` the time to the next revolution's first sample."""

    stamp: float
    scan_time: float
    samples: Samples


@dataclass
class RevolutionAssembler:
    """Cuts the sample stream into revolutions at S=1 (§1.8), as the SDK's grab does.

    Samples before the first S=1 are dropped (a partial revolution). Dropped and counted:
    a revolution with fewer than ``min_samples`` or more than ``max_samples``, and one more
    than ``MERGED`` times as long as the median of the last few (an S flag lost to
    corruption merges two revolutions; publishing 720° as one scan would smear it).
    A spurious S flag splits a revolution into two shorter ones, which are still true data.
    """

    MERGED = 1.5
    min_samples: int = 16
    max_samples: int = 4096
    revolutions: int = 0
    dropped: int = 0
    _recent: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=5))
    _parts: list[Samples] = field(default_factory=list)
    _count: int = 0
    _stamp: float | None = None

    def feed(self, samples: Samples, t: float) -> list[Revolution]:
        out: list[Revolution] = []
        cuts = np.flatnonzero(samples.start)
        prev = 0
        for cut in (*cuts.tolist(), len(samples)):
            piece = samples[prev:cut]
            if self._stamp is not None and len(piece):
                self._parts.append(piece)
                self._count += len(piece)
            if cut < len(samples):
                if self._stamp is not None:
                    rev = self._finish(t)
                    if rev is not None:
                        out.append(rev)
                self._stamp = t
                self._parts, self._count = [], 0
            prev = cut
        if self._count > self.max_samples:
            self.dropped += 1
            self._stamp, self._parts, self._count = None, [], 0
        return out

    def _finish(self, t: float) -> Revolution | None:
        assert self._stamp is not None
        n = self._count
        merged_revolution = bool(self._recent) and n > self.MERGED * statistics.median(self._recent)
        if not self.min_samples <= n <= self.max_samples or merged_revolution:
            self.dropped += 1
            return None
        self._recent.append(n)
        parts = self._parts
        merged = Samples(
            np.concatenate([p.start for p in parts]),
            np.concatenate([p.quality for p in parts]),
            np.concatenate([p.angle_deg for p in parts]),
            np.concatenate([p.distance_mm for p in parts]),
        )
        self.revolutions += 1
        return Revolution(self._stamp, t - self._stamp, merged)

    def reset(self) -> None:
        self._stamp, self._parts, self._count = None, [], 0


def in_sequence(angle_deg: F64Array, max_step_deg: float = 10.0) -> BoolArray:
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
