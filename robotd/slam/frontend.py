"""What the SLAM plugin does with each message, without the bus (the plugin is its shell).

Odometry is kept for a few seconds, to read the pose at a scan's stamp and the motion
during its revolution (:mod:`robotd.slam.deskew`). A scan is prepared on the event loop
(cheap: the odometry is there) and fed to the filter in a worker thread; the pose at any
later scan is the best particle's pose at the last update composed with the odometry
travelled since (the anchor). The benches and tests drive this class with the same calls
in the same order as the plugin.

Restart. What is saved (:class:`SavedSlam`) is the best particle's map, its pose there,
and the odometry pose and odom frame (``Odometry.epoch``) at that moment. What is trusted
when the daemon starts again, at the first scan:

- the saved map, if it loads whole and has this config's resolution;
- in the same odom frame, the pose odometry carries from the saved one (odometry was
  continuous: the base kept counting while the daemon was down), checked by matching the
  scan on the map within ``SAME_FRAME_REACH`` of it;
- in another odom frame (the base restarted too, so odometry says nothing about the time
  between), only the saved pose itself, within ``OTHER_FRAME_REACH``: the base stops
  within about 0.1 m when the daemon dies, and the pose was saved at the last update;
- either way, only if the scan then fits the map (``MATCHED_TO_TRUST`` of its beams end
  within two cells of a wall). Otherwise SLAM starts a new map in a new map frame and
  says so: everything kept in the old map frame (the centre, merges) no longer applies.

An odom frame that changes while the daemon runs (the driver reopened the base and could
not carry its pose on) is taken as a reset of odometry only: the filter goes on from its
particles' poses and the matcher absorbs the little the base moved meanwhile.
"""

from __future__ import annotations

import bisect
import collections
import io
import json
import math
import secrets
import zipfile
from dataclasses import dataclass

import numpy as np

from robotd.arrays import FloatArray
from robotd.config import RobotConfig
from robotd.frames import Pose2D
from robotd.messages import Odometry, Scan
from robotd.slam.deskew import LidarMount, beam_delays, deskew
from robotd.slam.grid import GridSnapshot
from robotd.slam.likelihood import Beams
from robotd.slam.mapio import MapServerMap
from robotd.slam.rbpf import Rbpf, StepInfo
from robotd.slam.scanmatch import relocalise

ODOM_HISTORY = 512
"""Odometry messages kept (about 10 s at the Kobuki's 50 Hz)."""
DESKEW_SAMPLES = 8
"""Odometry poses read across a revolution to move its beams."""
SAME_FRAME_REACH = (0.15, math.radians(5.0))
"""How far (m, rad) the first scan may fit from the pose odometry carried."""
OTHER_FRAME_REACH = (0.4, math.radians(20.0))
"""How far from the saved pose: the stop within ~0.1 m, the motion since the last save."""
MATCHED_TO_TRUST = 0.5
"""Fraction of the scan's beams that must end near a wall of the saved map."""
SAVED_FORMAT = 1


@dataclass(frozen=True, slots=True)
class Anchor:
    """The best pose in the map and the odometry pose at the same (last updated) scan."""

    map_pose: Pose2D
    odom_pose: Pose2D

    def extrapolate(self, odom: Pose2D) -> Pose2D:
        return self.map_pose @ (self.odom_pose.inverse() @ odom)


class OdometryBuffer:
    """Recent odometry, to read the pose at a scan's stamp (linear interpolation)."""

    def __init__(self, maxlen: int = ODOM_HISTORY) -> None:
        self._stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self._poses: collections.deque[Pose2D] = collections.deque(maxlen=maxlen)
        self.epoch: int | None = None
        """``Odometry.epoch`` of the newest message (the odom frame it is in)."""

    def add(self, msg: Odometry) -> None:
        if (self._stamps and msg.stamp < self._stamps[-1]) or msg.epoch != self.epoch:
            self._stamps.clear()
            self._poses.clear()
        self.epoch = msg.epoch
        self._stamps.append(msg.stamp)
        self._poses.append(msg.pose)

    def at(self, stamp: float) -> Pose2D | None:
        """Odometry pose at ``stamp``; clamped to the oldest/newest known, None if empty."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)
        if i == 0:
            return self._poses[0]
        if i >= len(stamps):
            return self._poses[-1]
        t0, t1 = stamps[i - 1], stamps[i]
        a, b = self._poses[i - 1], self._poses[i]
        f = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
        step = a.inverse() @ b
        return a @ Pose2D(f * step.x, f * step.y, f * step.theta)


@dataclass(frozen=True, eq=False)
class PreparedScan:
    """A scan ready for the filter: its stamp, odometry pose (in odom frame ``epoch``) and
    motion-compensated beams (ranges 0 where the device gave no valid return)."""

    stamp: float
    odom: Pose2D
    epoch: int
    angles: FloatArray
    ranges: FloatArray


@dataclass(frozen=True, eq=False)
class SavedSlam:
    """What SLAM keeps across a restart (module docstring). ``session`` names the map
    frame: a new map gets a new one."""

    session: str
    grid: GridSnapshot
    pose: Pose2D
    odom: Pose2D
    epoch: int

    def encode(self) -> bytes:
        """One npz file: the grid's arrays and a JSON description (one atomic write)."""
        meta = {
            "format": SAVED_FORMAT,
            "session": self.session,
            "delta": self.grid.delta,
            "origin": [self.grid.ox, self.grid.oy],
            "pose": list(self.pose.as_array()),
            "odom": list(self.odom.as_array()),
            "epoch": self.epoch,
        }
        buf = io.BytesIO()
        text = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez_compressed(buf, counts=self.grid.counts, means=self.grid.means, meta=text)
        return buf.getvalue()

    @classmethod
    def decode(cls, data: bytes) -> SavedSlam:
        """Raises ValueError (naming what is wrong) for anything that is not a saved map."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                meta = json.loads(npz["meta"].tobytes())
                counts = np.ascontiguousarray(npz["counts"], np.int32)
                means = np.ascontiguousarray(npz["means"], np.float32)
            if meta.get("format") != SAVED_FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, not {SAVED_FORMAT}")
            ox, oy = (float(v) for v in meta["origin"])
            pose = Pose2D(*(float(v) for v in meta["pose"]))
            odom = Pose2D(*(float(v) for v in meta["odom"]))
            grid = GridSnapshot(float(meta["delta"]), ox, oy, counts, means)
            saved = cls(str(meta["session"]), grid, pose, odom, int(meta["epoch"]))
        except (KeyError, TypeError, AttributeError, OSError, EOFError) as exc:
            raise ValueError(f"unreadable: {exc!r}") from None
        except (zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"unreadable: {exc}") from None
        grid.check()
        if not all(map(math.isfinite, (*pose.as_array(), *odom.as_array()))):
            raise ValueError("the saved pose is not finite")
        return saved

    def moved_to(self, pose: Pose2D, odom: Pose2D, epoch: int) -> SavedSlam:
        """The same map with a newer pose (saved more often than the map)."""
        return SavedSlam(self.session, self.grid, pose, odom, epoch)


@dataclass(frozen=True, slots=True)
class Restoration:
    """What became of a saved map at start: ``continued`` (same odom frame),
    ``relocalised`` (another one) or ``fresh`` (a new map), and why."""

    outcome: str
    reason: str
    matched: float = math.nan
    moved: float = math.nan
    """Distance (m) between where the scan fitted and where it was expected."""


class SlamFrontEnd:
    """The filter of one robot and what it needs around it (module docstring)."""

    def __init__(self, robot: RobotConfig, saved: SavedSlam | None = None) -> None:
        lidar = robot.devices.lidar
        self.cfg = robot.slam
        self.mount = LidarMount(lidar.mount_yaw_deg, lidar.mount_x, lidar.mount_y)
        # Scans arrive as ranges and bearings from base_link's origin (the lidar driver
        # re-expresses an off-centre mount), so the filter's laser sits at the origin.
        self.filter = Rbpf(robot.slam, gyro_heading=robot.devices.base.use_gyro_heading)
        self.odometry = OdometryBuffer()
        self.anchor: Anchor | None = None
        self.session = secrets.token_hex(8)
        self.epoch: int | None = None
        """The odom frame of the filter's odometry reference."""
        self.restoration: Restoration | None = None
        """Set at the first scan when a saved map was given."""
        self._saved = saved

    def add_odometry(self, msg: Odometry) -> None:
        self.odometry.add(msg)

    def prepare(self, scan: Scan) -> PreparedScan | None:
        """The scan with its odometry pose and every beam moved to the pose at its stamp;
        None while there is no odometry."""
        odom = self.odometry.at(scan.stamp)
        if odom is None:
            return None
        ranges = np.where(scan.valid, scan.ranges, 0.0)
        angles = scan.angles
        if scan.scan_time > 0.0:
            # The revolution has ended when its message arrives, so odometry covers it.
            times = np.linspace(0.0, scan.scan_time, DESKEW_SAMPLES + 1)
            inverse = odom.inverse()
            at = (self.odometry.at(scan.stamp + t) for t in times)
            motion = np.array([(inverse @ p).as_array() for p in at if p is not None])
            delays = beam_delays(angles, ranges, scan.scan_time, self.mount)
            angles, ranges = deskew(angles, ranges, delays, times, motion)
        epoch = self.odometry.epoch
        assert epoch is not None
        return PreparedScan(scan.stamp, odom, epoch, angles, ranges)

    def pose(self, odom: Pose2D) -> Pose2D | None:
        """The robot's pose in the map at odometry pose ``odom`` (None before the first
        update)."""
        return None if self.anchor is None else self.anchor.extrapolate(odom)

    def step(self, scan: PreparedScan) -> StepInfo:
        """One filter step (a worker thread's job); moves the anchor when it updated."""
        if self._saved is not None:
            saved, self._saved = self._saved, None
            self.restoration = self._restore(saved, scan)
            if self.restoration.outcome != "fresh":
                return StepInfo(True, self.filter.neff)
        if self.epoch is not None and scan.epoch != self.epoch and self.anchor is not None:
            self.filter.rebase(scan.odom.as_array(), scan.stamp)
            self.anchor = Anchor(self.anchor.map_pose, scan.odom)
        self.epoch = scan.epoch
        info = self.filter.process(scan.stamp, scan.odom.as_array(), scan.angles, scan.ranges)
        if info.processed:
            best = self.filter.best_pose()
            self.anchor = Anchor(Pose2D(*best.tolist()), scan.odom)
        return info

    def _restore(self, saved: SavedSlam, scan: PreparedScan) -> Restoration:
        """Go on in the saved map, or decide to start afresh (module docstring)."""
        grid = saved.grid
        if not math.isclose(grid.delta, self.cfg.delta, rel_tol=1e-9):
            return Restoration("fresh", f"saved cells are {grid.delta} m, not {self.cfg.delta}")
        if grid.counts.shape[0] == 0:
            return Restoration("fresh", "the saved map is empty")
        if scan.epoch == saved.epoch:
            outcome, reach = "continued", SAME_FRAME_REACH
            predicted = saved.pose @ (saved.odom.inverse() @ scan.odom)
        else:
            outcome, reach = "relocalised", OTHER_FRAME_REACH
            predicted = saved.pose
        self.filter.restore(grid, predicted.as_array(), scan.odom.as_array(), scan.stamp)
        g, cfg = self.filter.grids, self.cfg
        beams = Beams.prepare(scan.angles, scan.ranges, cfg.maxUrange, cfg.lskip)
        found, matched = relocalise(
            g.tables[0], g.mean, g.ox, g.oy, g.delta, beams, self.filter.laser,
            cfg.kernelSize, cfg.sigma, predicted.as_array(), *reach,
        )  # fmt: skip
        pose = Pose2D(*found.tolist())
        moved = math.hypot(pose.x - predicted.x, pose.y - predicted.y)
        if matched < MATCHED_TO_TRUST:
            self.filter = Rbpf(self.cfg, gyro_heading=self.filter.gyro_heading)
            why = f"the scan does not fit the saved map ({matched:.0%} of beams near a wall)"
            return Restoration("fresh", why, matched, moved)
        self.filter.restore(grid, found, scan.odom.as_array(), scan.stamp)
        self.anchor = Anchor(pose, scan.odom)
        self.session, self.epoch = saved.session, scan.epoch
        return Restoration(outcome, "the scan fits the saved map", matched, moved)

    def saved(self) -> SavedSlam | None:
        """What to keep for a restart (None before the first update)."""
        if self.anchor is None or self.epoch is None:
            return None
        grid = self.filter.snapshot()
        return SavedSlam(
            self.session, grid, self.anchor.map_pose, self.anchor.odom_pose, self.epoch
        )

    def grid_map(self) -> MapServerMap:
        return self.filter.grid_map()
