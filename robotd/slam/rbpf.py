"""The Rao-Blackwellized particle filter of Grisetti et al. 2007 (report §2.3.3, steps 1-7).

Per processed scan and particle: (1) the guess x' = x_t-1 * u from the odometry increment
(the report's step 1; starting from a motion-model draw instead, as slam_gmapping does,
lost the heading at sharp turns on ACES and was worse on Intel); (2) hill-climbing scan
matching on the particle's own map; (3) K samples around the peak and the Gaussian fit of
eqs. 2.14-2.16; (4) the new pose drawn from that Gaussian; (5) the weight multiplied by eta
(eq. 2.17); (6) the map update; (7) resampling only when N_eff < resampleThreshold * N
(eq. 2.18). When the matcher finds nothing (score at most minimumScore) the pose is drawn
from the motion model alone, as the report says; so it is when the match strays from the
odometry by more than ``match_gate`` standard deviations of the motion model.

Every particle's map also traces free space, so the published map is the best particle's
own (slam_gmapping runs the filter on endpoint maps and re-registers every scan along the
best path for each map update, which grows with the mission's length). Nothing else grows
with the mission unless the trajectory tree is kept (``keep_history``, the offline tool).
Weights are kept as logs. For N_eff and resampling they are normalised with gmapping's
gain 1 / (ogain N), which flattens the very peaked beam likelihood. The best particle is the
one with the largest accumulated log weight over its whole history (gmapping's weightSum),
kept relative to the largest so that it stays precise however long the mission.
All randomness comes from one numpy Generator seeded from the config, in a fixed order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robotd.arrays import FloatArray, IndexArray
from robotd.slam.config import SlamConfig
from robotd.slam.grid import TILE, GridSnapshot, TiledGrids
from robotd.slam.heading import scan_heading_constraint
from robotd.slam.likelihood import Beams
from robotd.slam.mapio import MapServerMap
from robotd.slam.motion import compose, gyro_heading_sigma, motion_sigmas, relative
from robotd.slam.scanmatch import propose, sample_offsets


def effective_sample_size(weights: FloatArray) -> float:
    """N_eff of normalised weights (eq. 2.18)."""
    return float(1.0 / np.sum(weights * weights))


def normalized_weights(log_weights: FloatArray, ogain: float) -> FloatArray:
    """gmapping's normalisation: exp(gain (l - max)) with gain = 1 / (ogain N), summing to 1."""
    gain = 1.0 / (ogain * log_weights.shape[0])
    w = np.exp(gain * (log_weights - log_weights.max()))
    return np.asarray(w / w.sum(), dtype=np.float64)


def systematic_resample(weights: FloatArray, u0: float) -> IndexArray:
    """Low-variance resampling: N evenly spaced pointers from offset u0 in [0, 1)."""
    n = weights.shape[0]
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    pointers = (u0 + np.arange(n)) / n
    return np.asarray(np.searchsorted(cdf, pointers, side="right"), dtype=np.intp)


@dataclass
class History:
    """Per processed scan: stamp, every particle's pose and its parent's index (gmapping's
    trajectory tree, from which the best particle's path is read). It grows with every
    processed scan, so only the offline tool keeps one."""

    stamps: list[float] = field(default_factory=list)
    poses: list[FloatArray] = field(default_factory=list)
    parents: list[IndexArray] = field(default_factory=list)

    def trajectory(self, particle: int) -> tuple[FloatArray, FloatArray]:
        """Stamps and poses ``[T, 3]`` of one particle's ancestry, oldest first."""
        out = np.empty((len(self.poses), 3))
        i = particle
        for t in range(len(self.poses) - 1, -1, -1):
            out[t] = self.poses[t][i]
            i = int(self.parents[t][i])
        return np.asarray(self.stamps), out


@dataclass
class StepInfo:
    """What one call of :meth:`Rbpf.process` did."""

    processed: bool
    neff: float = 0.0
    resampled: bool = False
    matched: int = 0
    strayed: int = 0
    """Particles whose match was refused for straying from the odometry (``match_gate``)."""


class Rbpf:
    """The filter state: particle poses, log weights, their maps and (optionally) history."""

    def __init__(
        self,
        config: SlamConfig,
        laser: tuple[float, float] = (0.0, 0.0),
        keep_history: bool = False,
        generate_map: bool = True,
        gyro_heading: bool = False,
    ) -> None:
        self.cfg = config
        self.generate_map = generate_map
        self.gyro_heading = gyro_heading
        self.n = config.particles
        self.laser = np.array([laser[0], laser[1], 0.0])
        self.rng = np.random.default_rng(config.seed)
        self.grids = TiledGrids(
            self.n, config.delta, config.xmin, config.ymin, config.xmax, config.ymax
        )
        self.poses = np.zeros((self.n, 3))
        self.log_weights = np.zeros(self.n)
        self.weight_sum = np.zeros(self.n)
        self.offsets = sample_offsets(
            config.llsamplerange, config.llsamplestep, config.lasamplerange, config.lasamplestep
        )
        self.history: History | None = History() if keep_history else None
        self.processed = 0
        self.resamples = 0
        self.neff = float(self.n)
        self._last_odom: FloatArray | None = None  # odometry at the previous scan
        self._update_odom: FloatArray | None = None  # odometry at the last processed scan
        self._update_stamp = 0.0
        self._linear = 0.0
        self._angular = 0.0
        self._copy_of = np.full(self.n, -1, np.intp)  # see scanmatch.propose

    @property
    def best(self) -> int:
        return int(np.argmax(self.weight_sum))

    @property
    def update_odom(self) -> FloatArray | None:
        """Odometry pose of the last processed scan (to extrapolate the pose between updates)."""
        return self._update_odom

    def best_pose(self) -> FloatArray:
        return np.asarray(self.poses[self.best].copy())

    def grid_map(self, particle: int | None = None) -> MapServerMap:
        """A particle's own map (the best one's by default), as slam_gmapping publishes it
        (every scan registered along that particle's path, with free space): the grids
        trace free space (``generate_map``), so it costs one export."""
        if not self.generate_map:
            raise RuntimeError("the filter was built without generate_map")
        return cropped_map(self.grids, self.best if particle is None else particle, self.cfg)

    def snapshot(self) -> GridSnapshot:
        """The best particle's grid, to save (see :meth:`restore`)."""
        return self.grids.snapshot(self.best)

    def restore(self, snap: GridSnapshot, pose: FloatArray, odom: FloatArray, stamp: float) -> None:
        """Go on from a saved grid: every particle at ``pose`` on it, at odometry ``odom``."""
        self.grids.restore(snap)
        self.poses[:] = pose
        self.log_weights[:] = 0.0
        self.weight_sum[:] = 0.0
        self.rebase(odom, stamp)
        self._copy_of = np.zeros(self.n, np.intp)
        self._copy_of[0] = -1  # all alike: the next proposal matches once

    def rebase(self, odom: FloatArray, stamp: float) -> None:
        """Odometry starts afresh at ``odom`` (a new odom frame): what it moved since the
        last update is lost, and the next increments are taken from here."""
        self._last_odom = self._update_odom = np.asarray(odom, dtype=np.float64)
        self._update_stamp = stamp
        self._linear = self._angular = 0.0

    def _due(self, stamp: float, odom: FloatArray) -> bool:
        """gmapping's update rule: travelled linearUpdate, turned angularUpdate, or timed out."""
        assert self._last_odom is not None
        step = relative(self._last_odom, odom)
        self._linear += math.hypot(step[0], step[1])
        self._angular += abs(step[2])
        self._last_odom = odom
        temporal = self.cfg.temporalUpdate
        return (
            self._linear >= self.cfg.linearUpdate
            or self._angular >= self.cfg.angularUpdate
            or (temporal >= 0.0 and stamp - self._update_stamp > temporal)
        )

    def process(
        self, stamp: float, odom: FloatArray, angles: FloatArray, ranges: FloatArray
    ) -> StepInfo:
        """Feed one scan with the odometry pose at its time; returns whether it was used.

        ``angles`` are the beam directions in the robot frame, ``ranges`` in metres with 0
        for beams without a valid return.
        """
        odom = np.asarray(odom, dtype=np.float64)
        angles = np.ascontiguousarray(angles, dtype=np.float64)
        ranges = np.ascontiguousarray(ranges, dtype=np.float64)
        ranges = np.where(np.isfinite(ranges), ranges, 0.0)
        if self._last_odom is None:
            self._last_odom = self._update_odom = odom
            self._update_stamp = stamp
            self.poses[:] = odom
            self._integrate(np.zeros(self.n, np.intp), angles, ranges)
            self._record(stamp, np.zeros(self.n, np.intp))
            return StepInfo(True, self.neff)
        if not self._due(stamp, odom):
            return StepInfo(False, self.neff)
        assert self._update_odom is not None
        u = relative(self._update_odom, odom)
        dt = stamp - self._update_stamp
        self._update_odom, self._update_stamp = odom, stamp
        self._linear = self._angular = 0.0
        matched, strayed = self._propose(u, dt, angles, ranges)
        weights = normalized_weights(self.log_weights, self.cfg.ogain)
        self.neff = effective_sample_size(weights)
        resampled = self.neff < self.cfg.resampleThreshold * self.n
        if resampled:
            idx = systematic_resample(weights, float(self.rng.random()))
            self.poses = self.poses[idx]
            self.weight_sum = self.weight_sum[idx]
            self.log_weights[:] = 0.0
            self.resamples += 1
        else:
            idx = np.arange(self.n, dtype=np.intp)
        # Only differences between particles matter: keep the sums near 0 all day long.
        self.weight_sum -= self.weight_sum.max()
        self._integrate(idx, angles, ranges)
        self._record(stamp, idx)
        return StepInfo(True, self.neff, resampled, matched, strayed)

    def _propose(
        self, u: FloatArray, dt: float, angles: FloatArray, ranges: FloatArray
    ) -> tuple[int, int]:
        """Steps 1-5 for every particle; returns how many scan matches succeeded and how
        many strayed from the odometry (``match_gate``)."""
        cfg = self.cfg
        sigma = motion_sigmas(u, cfg.srr, cfg.srt, cfg.rot_trans, cfg.stt)
        if self.gyro_heading:
            sigma[2] = gyro_heading_sigma(u[2], dt, cfg.gyro_stt, cfg.gyro_drift)
        draws = self.rng.standard_normal((self.n, 3))
        beams = Beams.prepare(angles, ranges, cfg.maxUrange, cfg.lskip)
        information, valley = -1.0, np.zeros(2)
        if self.gyro_heading and cfg.heading_point_sigma > 0.0:
            information, valley = scan_heading_constraint(
                self.laser, beams.ca, beams.sa, beams.ranges, beams.use, cfg.heading_point_sigma
            )
        g = self.grids
        log_eta = np.empty(self.n)
        matched, strayed = propose(
            g.tables, g.mean, g.ox, g.oy, g.delta, self.poses, self._copy_of, u, sigma, draws,
            self.laser, beams.ca, beams.sa, beams.ranges, beams.use, cfg.kernelSize, cfg.sigma,
            cfg.lsigma, cfg.lstep, cfg.astep, cfg.iterations, cfg.angularOdometryReliability,
            cfg.linearOdometryReliability, cfg.minimumScore, self.offsets, information, valley,
            cfg.match_gate, log_eta,
        )  # fmt: skip
        self.log_weights += log_eta
        self.weight_sum += log_eta
        return int(matched), int(strayed)

    def _integrate(self, idx: IndexArray, angles: FloatArray, ranges: FloatArray) -> None:
        """Step 6 once per surviving ancestor, then share its tiles among its copies (which
        the next proposal then matches once: same pose, same map)."""
        ancestors, first = np.unique(idx, return_index=True)
        self.grids.register(
            ancestors, self.poses[first], self.laser, angles, ranges, self.cfg.maxRange,
            self.cfg.maxUrange, self.generate_map,
        )  # fmt: skip
        self._copy_of = np.full(self.n, -1, np.intp)
        if not np.array_equal(idx, np.arange(self.n)):
            self.grids.resample(idx)
            first_copy = first[np.searchsorted(ancestors, idx)]
            self._copy_of = np.where(first_copy == np.arange(self.n), -1, first_copy)
        self.processed += 1

    def _record(self, stamp: float, idx: IndexArray) -> None:
        if self.history is not None:
            self.history.stamps.append(stamp)
            self.history.poses.append(self.poses.copy())
            self.history.parents.append(idx.copy())

    def trajectory(self) -> tuple[FloatArray, FloatArray]:
        """The best particle's path at every processed scan (needs ``keep_history``)."""
        if self.history is None:
            raise RuntimeError("the filter was built without keep_history")
        return self.history.trajectory(self.best)

    def extrapolate(self, odom: FloatArray) -> FloatArray:
        """Best pose composed with the odometry moved since the last update."""
        if self._update_odom is None:
            return np.asarray(odom, dtype=np.float64)
        return compose(self.best_pose(), relative(self._update_odom, odom))


def cropped_map(grids: TiledGrids, particle: int, config: SlamConfig) -> MapServerMap:
    """One particle's grid as a ROS map, cropped to the tiles it holds."""
    data = grids.occupancy(particle, config.occ_thresh)
    rows, cols = np.nonzero(grids.tables[particle] >= 0)
    if rows.size == 0:
        return MapServerMap(data, grids.delta, (grids.ox, grids.oy, 0.0))
    r0, r1 = rows.min() * TILE, (rows.max() + 1) * TILE
    c0, c1 = cols.min() * TILE, (cols.max() + 1) * TILE
    origin = (grids.ox + c0 * grids.delta, grids.oy + r0 * grids.delta, 0.0)
    return MapServerMap(np.ascontiguousarray(data[r0:r1, c0:c1]), grids.delta, origin)


def map_along_path(
    config: SlamConfig,
    laser: FloatArray,
    path: FloatArray,
    scans: list[tuple[FloatArray, FloatArray]],
) -> MapServerMap:
    """The map of ``scans`` (angles, ranges) registered with free space along ``path``
    [T, 3]: what a filter of endpoint maps (no ``generate_map``) publishes at the end."""
    cfg = config
    grids = TiledGrids(1, cfg.delta, cfg.xmin, cfg.ymin, cfg.xmax, cfg.ymax)
    one = np.zeros(1, np.intp)
    for pose, (angles, ranges) in zip(path, scans, strict=True):
        grids.register(one, pose, laser, angles, ranges, cfg.maxRange, cfg.maxUrange, True)
    return cropped_map(grids, 0, cfg)
