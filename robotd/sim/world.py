"""The simulated world: robots in a scene, their lidars and bases, and the ground truth.

Time. The world runs on a fixed grid ``t_k = t0 + k·dt`` (5 ms by default) and only moves
forward when somebody asks: :meth:`World.step_to` advances whole steps up to ``t``. Every
read is a pure function of the recorded step history (a ring of ``history_s`` seconds), so
it does not matter which robot's emulator asks first or how often:

- ``feedback(t)`` returns the state at step ``floor((t - t0)/dt)``;
- ``revolution(t)`` casts rays from the state at that step, predicting the robots' motion
  through the revolution (it lies in the future) from their current wheel speeds and
  targets; the noise is seeded by (seed, robot, step), not by call order;
- ``command(t, ...)`` takes effect from the first grid time ``>= t``.

The run is then a pure function of the seed and the command timeline, as long as no query
is ahead of a later command's timestamp (true when both come from one monotonic clock, as
in ``robotd sim``); a command stamped before the world's time is applied at once and
counted in :attr:`World.late_commands`.

Frames. World coordinates are the scene's (metres, counter-clockwise). The lidar sits at
the base's centre, its 0° forward, its angles clockwise (protocols.md §1.8): an object on
the robot's left (+90° counter-clockwise) appears at lidar angle 270°. Each robot's SLAM
map frame is its start pose, so :meth:`World.center_in_map` gives where its operator's
click lands in that robot's map.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, PositiveFloat

from robotd.arrays import FloatArray
from robotd.drivers.kobuki.protocol import MAX_SPEED_M_S, METRES_PER_TICK, WHEEL_BASE_M
from robotd.frames import Pose2D, wrap_angle
from robotd.sim import physics as ph
from robotd.sim.raycast import cast_rays
from robotd.sim.scene import Geometry, Scene, clicked_centers, compile_scene, robot_names
from robotd.sim.scene import start_poses as circle_start_poses
from robotd.sim.sources import BaseFeedback, LidarRevolution
from robotd.sim.truth import true_merge_angle


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LidarModel(_Model):
    """RPLidar A1 in standard scan mode (protocols.md §1.8, A1 datasheet)."""

    scan_rate_hz: PositiveFloat = 5.5
    samples: int = Field(360, ge=8)
    range_min_m: NonNegativeFloat = 0.15
    range_max_m: PositiveFloat = 12.0
    sigma_m: NonNegativeFloat = 0.003
    """Range noise: Gaussian with σ = sigma_m + sigma_rel · range."""
    sigma_rel: NonNegativeFloat = 0.005
    dropout: float = Field(0.01, ge=0.0, le=1.0)
    """Probability that a sample returns nothing (distance 0)."""
    quality: int = Field(47, ge=1, le=63)
    mount_x_m: float = 0.0
    """Lidar position forward of the base's centre (``devices.lidar.mount_x``)."""


class BodyModel(_Model):
    """A Turtlebot2 as the lidar and the bumpers see it (Fig. 3.2, Fig. 3.7)."""

    radius_m: PositiveFloat = 0.177
    """Kobuki base disc: what collides."""
    shaft_ring_m: PositiveFloat = 0.155
    """Distance of the four platform shafts from the centre: what other lidars see."""
    shaft_radius_m: PositiveFloat = 0.006
    shaft_angles_deg: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)
    post_radius_m: NonNegativeFloat = 0.02
    """The centre post (the other robot's lidar mount) seen in Fig. 3.7."""


class DriveModel(_Model):
    """Kobuki drive, encoders and gyro (protocols.md §2.7) and their errors."""

    wheel_base_m: PositiveFloat = WHEEL_BASE_M
    ticks_per_m: PositiveFloat = 1.0 / METRES_PER_TICK
    max_wheel_speed_m_s: PositiveFloat = MAX_SPEED_M_S
    acc_lin_m_s2: PositiveFloat = 1.0
    """Mechanical limits; above kobuki_core's software limiter (0.3 m/s², 3.5 rad/s²)."""
    acc_ang_rad_s2: PositiveFloat = 6.0
    slip_scale_sigma: NonNegativeFloat = 0.01
    """σ of each wheel's constant ground/encoder scale error, drawn once per robot."""
    slip_noise: NonNegativeFloat = 0.02
    """σ of the relative per-step slip noise."""
    gyro_scale_sigma: NonNegativeFloat = 0.002
    gyro_noise_rad_s: NonNegativeFloat = 0.003
    gyro_bias_sigma_rad_s: NonNegativeFloat = 3e-4
    """σ of the gyro's initial bias (about 1°/min)."""
    gyro_bias_walk: NonNegativeFloat = 2e-5
    """Bias random walk, rad/s per √s."""
    contact_m: PositiveFloat = 0.001
    """A gap below this touches (bumper pressed)."""


class WorldParams(_Model):
    dt_s: PositiveFloat = 0.005
    truth_rate_hz: PositiveFloat = 20.0
    history_s: PositiveFloat = 5.0
    click_sigma_m: NonNegativeFloat = 0.03
    """σ per axis of the operator's centre click."""
    lidar: LidarModel = LidarModel()
    body: BodyModel = BodyModel()
    drive: DriveModel = DriveModel()


@dataclass(frozen=True, slots=True)
class Collision:
    """A robot started touching something (``hit`` = a scene label or ``robot:<name>``)."""

    t: float
    robot: str
    hit: str
    pose: Pose2D
    bumper: int


class World:
    """Robots in a scene, stepped lazily (module docstring). Thread-safe."""

    def __init__(
        self,
        scene: Scene,
        n_robots: int = 3,
        *,
        poses: Sequence[Pose2D] | None = None,
        names: Sequence[str] | None = None,
        params: WorldParams | None = None,
        seed: int = 0,
        t0: float = 0.0,
        truth_path: Path | None = None,
    ) -> None:
        self.scene = scene
        self.params = p = params or WorldParams()
        self.geometry: Geometry = compile_scene(scene)
        if poses is None:
            poses = circle_start_poses(
                scene.center, n_robots, scene.circle_radius_m, scene.first_angle_deg
            )
        self.start_poses = list(poses)
        n = len(self.start_poses)
        self.names = list(names) if names is not None else robot_names(n)
        if len(self.names) != n:
            raise ValueError(f"{len(self.names)} names for {n} robots")
        self.seed = seed
        self.t0 = t0
        self.dt = p.dt_s
        self.clicked_centers = clicked_centers(scene.center, n, p.click_sigma_m, seed)
        self.late_commands = 0
        self.collisions: list[Collision] = []
        self._lock = threading.RLock()
        self._k = 0
        self._pending: list[tuple[int, int, float, float]] = []
        self._robot_label0 = len(self.geometry.labels)
        self._log_every = max(1, round(1.0 / (p.truth_rate_hz * self.dt)))
        self._truth_t: list[float] = []
        self._truth_poses: list[FloatArray] = []
        d = p.drive
        self._consts = np.zeros(ph.CONST_FIELDS)
        self._consts[ph.C_BASE] = d.wheel_base_m
        self._consts[ph.C_RADIUS] = p.body.radius_m
        self._consts[ph.C_ACC_LIN] = d.acc_lin_m_s2
        self._consts[ph.C_ACC_ANG] = d.acc_ang_rad_s2
        self._consts[ph.C_SLIP_NOISE] = d.slip_noise
        self._consts[ph.C_GYRO_NOISE] = d.gyro_noise_rad_s
        self._consts[ph.C_GYRO_RW] = d.gyro_bias_walk
        self._consts[ph.C_DT] = self.dt
        self._consts[ph.C_CONTACT] = d.contact_m

        setup = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 1])))
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 2])))
        self._params = np.zeros((n, ph.PARAM_FIELDS))
        self._params[:, ph.SLIP_L] = 1.0 + d.slip_scale_sigma * setup.standard_normal(n)
        self._params[:, ph.SLIP_R] = 1.0 + d.slip_scale_sigma * setup.standard_normal(n)
        self._params[:, ph.GYRO_SCALE] = 1.0 + d.gyro_scale_sigma * setup.standard_normal(n)
        self._state = np.zeros((n, ph.STATE_FIELDS))
        for i, pose in enumerate(self.start_poses):
            self._state[i, [ph.X, ph.Y, ph.TH]] = pose.x, pose.y, pose.theta
        self._state[:, ph.GB] = d.gyro_bias_sigma_rad_s * setup.standard_normal(n)
        self._state[:, ph.HIT] = -1.0
        for i in range(n):
            gap, label, _, _ = ph.robot_clearance(
                i,
                self._state[i, ph.X],
                self._state[i, ph.Y],
                self._state,
                self._consts,
                self.geometry.solid_segments,
                self.geometry.solid_circles,
                self.geometry.solid_arcs,
                self._robot_label0,
            )
            if gap < 0.0:
                raise ValueError(f"{self.names[i]} starts inside {self._label(label)}")
        self._hist = np.zeros((max(8, round(p.history_s / self.dt)), n, ph.STATE_FIELDS))
        self._hist[0] = self._state
        self._last_hit = np.full(n, -1.0)
        self._record_truth(0)
        self._truth_file: IO[str] | None = None
        if truth_path is not None:
            self._truth_file = truth_path.open("w")
            self._write({"type": "header", **self.describe()})
            self._write_pose(0)

    # ----------------------------------------------------------------- time and commands
    @property
    def time(self) -> float:
        return self.t0 + self._k * self.dt

    def _step_index(self, t: float) -> int:
        return max(0, math.floor((t - self.t0) / self.dt + 1e-9))

    def step_to(self, t: float) -> None:
        """Advance whole physics steps up to time ``t`` (a no-op for the past)."""
        target = self._step_index(t)
        with self._lock:
            while True:
                self._apply_due()
                if self._k >= target:
                    return
                nxt = self._pending[0][0] if self._pending else target
                self._advance(min(nxt, target) - self._k)

    def _apply_due(self) -> None:
        """Set the targets of commands due at the current step (in the state and its record)."""
        row = self._hist[self._k % len(self._hist)]
        while self._pending and self._pending[0][0] <= self._k:
            _, i, tl, tr = self._pending.pop(0)
            self._state[i, ph.TL] = row[i, ph.TL] = tl
            self._state[i, ph.TR] = row[i, ph.TR] = tr

    def compile_kernels(self) -> None:
        """Compile the physics and ray-casting kernels without moving the world. numba
        caches them on disk, but on a cold cache (a fresh checkout, a new Python) the first
        call of each takes seconds: call this off the event loop before the devices run."""
        with self._lock:
            ph.advance(
                self._state.copy(),
                self._params,
                self._consts,
                np.zeros((0, len(self.names), ph.NOISE_FIELDS)),
                self.geometry.solid_segments,
                self.geometry.solid_circles,
                self.geometry.solid_arcs,
                self._robot_label0,
                self._hist.copy(),
                self._k,
            )
        self.revolution(0, self.time)

    def _advance(self, steps: int) -> None:
        chunk = len(self._hist) // 2
        while steps > 0:
            m = min(steps, chunk)
            noise = self._rng.standard_normal((m, len(self.names), ph.NOISE_FIELDS))
            ph.advance(
                self._state,
                self._params,
                self._consts,
                noise,
                self.geometry.solid_segments,
                self.geometry.solid_circles,
                self.geometry.solid_arcs,
                self._robot_label0,
                self._hist,
                self._k,
            )
            for k in range(self._k + 1, self._k + m + 1):
                self._after_step(k)
            self._k += m
            steps -= m

    def command(self, i: int, t: float, left_mm_s: float, right_mm_s: float) -> None:
        """Wheel speed targets of robot ``i`` from time ``t`` on (clamped to the motors' limit)."""
        if not (math.isfinite(t) and math.isfinite(left_mm_s) and math.isfinite(right_mm_s)):
            raise ValueError(f"non-finite command t={t} left={left_mm_s} right={right_mm_s}")
        if not 0 <= i < len(self.names):
            raise IndexError(f"no robot {i} in a world of {len(self.names)}")
        vmax = self.params.drive.max_wheel_speed_m_s
        tl = min(vmax, max(-vmax, left_mm_s / 1000.0))
        tr = min(vmax, max(-vmax, right_mm_s / 1000.0))
        k = max(0, math.ceil((t - self.t0) / self.dt - 1e-9))
        with self._lock:
            if k < self._k:
                self.late_commands += 1
                k = self._k
            at = len(self._pending)
            while at > 0 and self._pending[at - 1][0] > k:
                at -= 1
            self._pending.insert(at, (k, i, tl, tr))
            self._apply_due()

    # ----------------------------------------------------------------- reads
    def _row(self, t: float) -> tuple[int, FloatArray]:
        """(step, state of all robots at that step) for time ``t``; steps the world there."""
        k = self._step_index(t)
        self.step_to(t)
        if k <= self._k - len(self._hist):
            raise ValueError(
                f"t={t:.3f} is older than the world's {self.params.history_s} s history"
            )
        return k, self._hist[k % len(self._hist)].copy()

    def feedback(self, i: int, t: float) -> BaseFeedback:
        """Robot ``i``'s encoders, gyro and bumpers at time ``t`` (cumulative ticks)."""
        with self._lock:
            _, rows = self._row(t)
        row = rows[i]
        tpm = self.params.drive.ticks_per_m
        return BaseFeedback(
            left_ticks=math.floor(row[ph.EL] * tpm),
            right_ticks=math.floor(row[ph.ER] * tpm),
            heading_rad=wrap_angle(float(row[ph.GH])),
            rate_rad_s=float(row[ph.GR]),
            bumper=int(row[ph.BUMP]),
        )

    def revolution(self, i: int, t: float) -> LidarRevolution:
        """Robot ``i``'s lidar revolution starting at ``t``, clockwise angles (module docstring)."""
        with self._lock:
            k, rows = self._row(t)
        lid = self.params.lidar
        period = 1.0 / lid.scan_rate_hz
        j = np.arange(lid.samples, dtype=np.float64)
        # Sample times after the recorded step t_k <= t (t need not be on the grid).
        lag = max(0.0, t - (self.t0 + k * self.dt))
        offsets: FloatArray = lag + j * (period / lid.samples)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, 3, i, k])))
        step_deg = 360.0 / lid.samples
        angles_deg: FloatArray = (rng.uniform(0.0, step_deg) + j * step_deg) % 360.0
        track = ph.predict_track(
            rows[i], self._params[i, ph.SLIP_L], self._params[i, ph.SLIP_R], self._consts, offsets
        )
        world_angle: FloatArray = track[:, 2] - np.radians(angles_deg)
        circles = [self.geometry.visible_circles]
        mid = np.array([lag + 0.5 * period])
        for other in range(len(self.names)):
            if other == i:
                continue
            pose = ph.predict_track(
                rows[other],
                self._params[other, ph.SLIP_L],
                self._params[other, ph.SLIP_R],
                self._consts,
                mid,
            )[0]
            circles.append(self._body_circles(Pose2D(*pose), self._robot_label0 + other))
        ox = track[:, 0] + lid.mount_x_m * np.cos(track[:, 2])
        oy = track[:, 1] + lid.mount_x_m * np.sin(track[:, 2])
        true = cast_rays(
            ox,
            oy,
            world_angle,
            self.geometry.visible_segments,
            np.vstack(circles),
            self.geometry.visible_arcs,
        )
        valid = np.isfinite(true)
        sigma = lid.sigma_m + lid.sigma_rel * np.where(valid, true, 0.0)
        measured = np.where(valid, true, 0.0) + rng.standard_normal(lid.samples) * sigma
        valid &= (measured >= lid.range_min_m) & (measured <= lid.range_max_m)
        valid &= rng.random(lid.samples) >= lid.dropout
        return LidarRevolution(
            angles_deg=angles_deg,
            distances_mm=np.where(valid, measured * 1000.0, 0.0),
            quality=np.where(valid, lid.quality, 0).astype(np.uint8),
        )

    def _body_circles(self, pose: Pose2D, label: int) -> FloatArray:
        """The four shafts and the centre post of a robot at ``pose``: (k, 4) circles."""
        b = self.params.body
        a = np.radians(np.asarray(b.shaft_angles_deg))
        local = b.shaft_ring_m * np.stack([np.cos(a), np.sin(a)], axis=1)
        rows = [[*xy, b.shaft_radius_m, label] for xy in pose.apply(local)]
        if b.post_radius_m > 0.0:
            rows.append([pose.x, pose.y, b.post_radius_m, label])
        return np.array(rows, dtype=np.float64)

    def pose(self, i: int) -> Pose2D:
        """Robot ``i``'s true pose now."""
        with self._lock:
            x, y, th = self._state[i, [ph.X, ph.Y, ph.TH]]
        return Pose2D(float(x), float(y), wrap_angle(float(th)))

    def pose_at(self, i: int, t: float) -> Pose2D:
        """Robot ``i``'s true pose at the physics step of time ``t`` (within the history)."""
        with self._lock:
            _, rows = self._row(t)
        x, y, th = rows[i, [ph.X, ph.Y, ph.TH]]
        return Pose2D(float(x), float(y), wrap_angle(float(th)))

    def center_in_map(self, i: int) -> tuple[float, float]:
        """Robot ``i``'s clicked centre in its own map frame (its start pose)."""
        x, y = self.start_poses[i].inverse().apply(self.clicked_centers[i])
        return float(x), float(y)

    def merge_angle(self, ours: int, peer: int) -> float:
        """The true :class:`~robotd.messages.MergeResult` rotation of ``peer`` into ``ours``."""
        return true_merge_angle(self.start_poses[ours], self.start_poses[peer])

    def trajectory(self) -> tuple[FloatArray, FloatArray]:
        """Logged true poses: times (T,) and poses (T, n, 3)."""
        with self._lock:
            return np.array(self._truth_t), np.array(self._truth_poses).reshape(
                -1, len(self.names), 3
            )

    def describe(self) -> dict[str, object]:
        """The run's set-up, as the truth log's header records it."""
        return {
            "scene": self.scene.name,
            "scene_def": self.scene.to_json(),
            "seed": self.seed,
            "t0": self.t0,
            "dt": self.dt,
            "center": list(self.scene.center),
            "circle_radius_m": self.scene.circle_radius_m,
            "params": self.params.model_dump(mode="json"),
            "robots": [
                {
                    "name": name,
                    "start": [pose.x, pose.y, pose.theta],
                    "clicked_center": self.clicked_centers[i].tolist(),
                    "center_in_map": list(self.center_in_map(i)),
                }
                for i, (name, pose) in enumerate(zip(self.names, self.start_poses, strict=True))
            ],
        }

    # ----------------------------------------------------------------- ground truth
    def _label(self, label: int) -> str:
        if label >= self._robot_label0:
            return f"robot:{self.names[label - self._robot_label0]}"
        return self.geometry.labels[label] if label >= 0 else "nothing"

    def _record_truth(self, k: int) -> None:
        self._truth_t.append(self.t0 + k * self.dt)
        self._truth_poses.append(self._hist[k % len(self._hist), :, : ph.TH + 1].copy())

    def _after_step(self, k: int) -> None:
        row = self._hist[k % len(self._hist)]
        if k % self._log_every == 0:
            self._record_truth(k)
            self._write_pose(k)
        hits = row[:, ph.HIT]
        for i in np.flatnonzero((hits >= 0) & (hits != self._last_hit)):
            hit = Collision(
                t=self.t0 + k * self.dt,
                robot=self.names[i],
                hit=self._label(int(hits[i])),
                pose=Pose2D(*row[i, : ph.TH + 1]),
                bumper=int(row[i, ph.BUMP]),
            )
            self.collisions.append(hit)
            self._write(
                {
                    "type": "collision",
                    "t": hit.t,
                    "robot": hit.robot,
                    "hit": hit.hit,
                    "pose": [hit.pose.x, hit.pose.y, hit.pose.theta],
                    "bumper": hit.bumper,
                }
            )
        self._last_hit = hits.copy()

    def _write_pose(self, k: int) -> None:
        poses = self._hist[k % len(self._hist), :, : ph.TH + 1]
        self._write({"type": "poses", "t": self.t0 + k * self.dt, "poses": poses.tolist()})
        if self._truth_file is not None and k % (self._log_every * 20) == 0:
            self._truth_file.flush()  # a killed run still leaves its truth behind

    def _write(self, record: dict[str, object]) -> None:
        if self._truth_file is not None:
            self._truth_file.write(json.dumps(record) + "\n")

    def close(self) -> None:
        with self._lock:
            if self._truth_file is not None:
                self._truth_file.close()
                self._truth_file = None

    def __enter__(self) -> World:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ----------------------------------------------------------------- sources
    def lidar(self, i: int) -> WorldLidar:
        return WorldLidar(self, i)

    def base(self, i: int) -> WorldBase:
        return WorldBase(self, i)


class WorldLidar:
    """Robot ``index``'s RPLidar, a :class:`robotd.sim.sources.LidarSource`."""

    def __init__(self, world: World, index: int) -> None:
        self.world = world
        self.index = index
        self.scan_rate_hz = world.params.lidar.scan_rate_hz

    def revolution(self, t: float) -> LidarRevolution:
        return self.world.revolution(self.index, t)


class WorldBase:
    """Robot ``index``'s Kobuki, a :class:`robotd.sim.sources.BaseSource`."""

    def __init__(self, world: World, index: int) -> None:
        self.world = world
        self.index = index

    def command(self, t: float, left_mm_s: float, right_mm_s: float) -> None:
        self.world.command(self.index, t, left_mm_s, right_mm_s)

    def feedback(self, t: float) -> BaseFeedback:
        return self.world.feedback(self.index, t)
