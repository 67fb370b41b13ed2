"""The Rao-Blackwellized particle filter of Grisetti et al. 2007 (report §2.3.3, steps 1-7).

Per processed scan and particle: (1) the guess x' = x_t-1 * u from the odometry increment
(the report's step 1; starting from a motion-model draw instead, as slam_gmapping does,
lost the heading at sharp turns on ACES and was worse on Intel); (2) hill-climbing scan
matching on the particle's own map; (3) K samples around the peak and the Gaussian fit of
eqs. 2.14-2.16; (4) the new pose drawn from that Gaussian; (5) the weight multiplied by eta
(eq. 2.17); (6) the map update; (7) resampling only when N_eff < resampleThreshold * N
(eq. 2.18). When the matcher finds nothing (score at most minimumScore) the pose is drawn
from the motion model alone, as the report says.

The particles' maps hold endpoints only (slam_gmapping runs the filter with generateMap
off); the published map, with free space, is rebuilt along the best particle's path.
Weights are kept as logs. For N_eff and resampling they are normalised with gmapping's
gain 1 / (ogain N), which flattens the very peaked beam likelihood. The best particle is the
one with the largest accumulated log weight over its whole history (gmapping's weightSum).
All randomness comes from one numpy Generator seeded from the config, in a fixed order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from robotd.config import SlamConfig
from robotd.slam.grid import TILE, TiledGrids
from robotd.slam.likelihood import Beams, scan_likelihood
from robotd.slam.mapio import GridMap
from robotd.slam.motion import (
    compose,
    motion_log_density,
    motion_sigmas,
    relative,
    sample_motion,
)
from robotd.slam.scanmatch import fit_proposal, hill_climb, sample_offsets

FloatArray = npt.NDArray[np.float64]
IndexArray = npt.NDArray[np.intp]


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
    """Per processed scan: stamp, every particle's pose, its parent's index and the scan
    (gmapping's trajectory tree, from which the published map is rebuilt)."""

    stamps: list[float] = field(default_factory=list)
    poses: list[FloatArray] = field(default_factory=list)
    parents: list[IndexArray] = field(default_factory=list)
    scans: list[tuple[FloatArray, FloatArray]] = field(default_factory=list)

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


class Rbpf:
    """The filter state: particle poses, log weights, their maps and (optionally) history."""

    def __init__(
        self,
        config: SlamConfig,
        laser: tuple[float, float] = (0.0, 0.0),
        keep_history: bool = True,
    ) -> None:
        self.cfg = config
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
        self._mean = np.zeros(3)
        self._cov = np.zeros((3, 3))
        self._peak = np.zeros(3)
        self._map = TiledGrids(1, config.delta, config.xmin, config.ymin, config.xmax, config.ymax)
        self._map_path = np.zeros((0, 3))

    @property
    def best(self) -> int:
        return int(np.argmax(self.weight_sum))

    @property
    def update_odom(self) -> FloatArray | None:
        """Odometry pose of the last processed scan (to extrapolate the pose between updates)."""
        return self._update_odom

    def best_pose(self) -> FloatArray:
        return np.asarray(self.poses[self.best].copy())

    def grid_map(self, particle: int | None = None) -> GridMap:
        """A particle's map (the best one's by default) with free space, as slam_gmapping
        publishes it: every stored scan re-registered along that particle's path.

        The map is extended incrementally while the path's past stays the same (the usual
        case between resamplings) and rebuilt when the lineage changed.
        """
        if self.history is None:
            raise RuntimeError("the filter was built without keep_history")
        _, path = self.history.trajectory(self.best if particle is None else particle)
        done = self._map_path.shape[0]
        if done > path.shape[0] or not np.array_equal(self._map_path, path[:done]):
            cfg = self.cfg
            self._map = TiledGrids(1, cfg.delta, cfg.xmin, cfg.ymin, cfg.xmax, cfg.ymax)
            done = 0
        for t in range(done, path.shape[0]):
            angles, ranges = self.history.scans[t]
            self._map.register(
                0, path[t], self.laser, angles, ranges, self.cfg.maxRange, self.cfg.maxUrange,
                True,
            )  # fmt: skip
        self._map_path = path
        g = self._map
        data = g.occupancy(0, self.cfg.occ_thresh)
        rows, cols = np.nonzero(g.tables[0] >= 0)
        if rows.size == 0:
            return GridMap(data, g.delta, (g.ox, g.oy, 0.0))
        r0, r1 = rows.min() * TILE, (rows.max() + 1) * TILE
        c0, c1 = cols.min() * TILE, (cols.max() + 1) * TILE
        origin = (g.ox + c0 * g.delta, g.oy + r0 * g.delta, 0.0)
        return GridMap(np.ascontiguousarray(data[r0:r1, c0:c1]), g.delta, origin)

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
            self._record(stamp, np.zeros(self.n, np.intp), angles, ranges)
            return StepInfo(True, self.neff)
        if not self._due(stamp, odom):
            return StepInfo(False, self.neff)
        assert self._update_odom is not None
        u = relative(self._update_odom, odom)
        self._update_odom, self._update_stamp = odom, stamp
        self._linear = self._angular = 0.0
        matched = self._propose(u, angles, ranges)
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
        self._integrate(idx, angles, ranges)
        self._record(stamp, idx, angles, ranges)
        return StepInfo(True, self.neff, resampled, matched)

    def _propose(self, u: FloatArray, angles: FloatArray, ranges: FloatArray) -> int:
        """Steps 1-5 for every particle; returns how many scan matches succeeded."""
        cfg = self.cfg
        sigma = motion_sigmas(u, cfg.srr, cfg.srt, cfg.str, cfg.stt)
        draws = self.rng.standard_normal((self.n, 3))
        beams = Beams.prepare(angles, ranges, cfg.maxUrange, cfg.lskip)
        g = self.grids
        matched = 0
        for i in range(self.n):
            prev = self.poses[i]
            guess = compose(prev, u)
            table = g.tables[i]
            score = hill_climb(
                table, g.acc, g.cnt, g.ox, g.oy, g.delta, guess, self.laser,
                beams.ca, beams.sa, beams.ranges, beams.use, cfg.kernelSize, cfg.sigma,
                cfg.lstep, cfg.astep, cfg.iterations, self._peak,
            )  # fmt: skip
            if score > cfg.minimumScore:
                matched += 1
                log_eta = fit_proposal(
                    table, g.acc, g.cnt, g.ox, g.oy, g.delta, self._peak, self.laser,
                    beams.ca, beams.sa, beams.ranges, beams.use, cfg.kernelSize, cfg.lsigma,
                    self.offsets, prev, u, sigma, self._mean, self._cov,
                )  # fmt: skip
                new = self._mean + _gaussian_draw(self._cov, draws[i])
                new[2] = math.remainder(new[2], 2.0 * math.pi)
            else:
                new = sample_motion(prev, u, sigma, draws[i])
                log_eta = scan_likelihood(
                    table, g.acc, g.cnt, g.ox, g.oy, g.delta, new, self.laser,
                    beams.ca, beams.sa, beams.ranges, beams.use, cfg.kernelSize, cfg.lsigma,
                    np.empty(ranges.shape[0]),
                ) + motion_log_density(prev, u, sigma, new)  # fmt: skip
            self.poses[i] = new
            self.log_weights[i] += log_eta
            self.weight_sum[i] += log_eta
        return matched

    def _integrate(self, idx: IndexArray, angles: FloatArray, ranges: FloatArray) -> None:
        """Step 6 once per surviving ancestor, then share its tiles among its copies."""
        for i in np.unique(idx):
            self.grids.register(
                int(i),
                self.poses[np.flatnonzero(idx == i)[0]],
                self.laser,
                angles,
                ranges,
                self.cfg.maxRange,
                self.cfg.maxUrange,
                False,
            )
        if not np.array_equal(idx, np.arange(self.n)):
            self.grids.resample(idx)
        self.processed += 1

    def _record(
        self, stamp: float, idx: IndexArray, angles: FloatArray, ranges: FloatArray
    ) -> None:
        if self.history is not None:
            self.history.scans.append((angles, ranges))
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


def _gaussian_draw(cov: FloatArray, normals: FloatArray) -> FloatArray:
    """A zero-mean draw with covariance ``cov`` (eigen-decomposed: it may be singular)."""
    vals, vecs = np.linalg.eigh(cov)
    return np.asarray(vecs @ (np.sqrt(np.maximum(vals, 0.0)) * normals), dtype=np.float64)
