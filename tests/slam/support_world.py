"""Worlds for the SLAM tests and benches.

A small synthetic one (a room of wall segments, a ray caster and a looped path with
systematically biased, noisy odometry), and the simulator's world (robotd.sim) read through
the drivers' byte codecs, as a daemon would, but in one process and faster than real time.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from robotd.drivers.kobuki.motion import DiffDriveOdometry
from robotd.drivers.kobuki.protocol import PacketFinder, decode_feedback
from robotd.drivers.rplidar.protocol import SampleDecoder, encode_samples
from robotd.drivers.rplidar.revolutions import RevolutionAssembler, revolution_to_scan
from robotd.frames import Pose2D
from robotd.messages import Odometry, Scan
from robotd.sim.kobuki_emu import KobukiEmulator
from robotd.sim.scene import Box, Chair, Point, Polyline, Primitive, Scene, load_scene
from robotd.sim.world import World, WorldParams
from robotd.slam.frontend import SlamFrontEnd

FloatArray = npt.NDArray[np.float64]

# An 8 m x 6 m room with a pillar and wall stubs, so that no pose looks like another.
ROOM: FloatArray = np.array(
    [
        [0.0, 0.0, 8.0, 0.0],
        [8.0, 0.0, 8.0, 6.0],
        [8.0, 6.0, 0.0, 6.0],
        [0.0, 6.0, 0.0, 0.0],
        [3.0, 2.5, 4.5, 2.5],
        [4.5, 2.5, 4.5, 3.5],
        [4.5, 3.5, 3.0, 3.5],
        [3.0, 3.5, 3.0, 2.5],
        [8.0, 2.0, 7.2, 2.0],
        [0.0, 4.5, 0.6, 4.2],
        [5.5, 6.0, 5.5, 5.4],
        [1.5, 0.0, 1.5, 0.5],
    ]
)


def cast(pose: FloatArray, angles: FloatArray, walls: FloatArray = ROOM) -> FloatArray:
    """Ranges from ``pose`` along ``angles`` (robot frame) to the nearest wall, 0 if none."""
    phi = pose[2] + angles
    dx, dy = np.cos(phi)[:, None], np.sin(phi)[:, None]
    ax, ay, bx, by = (walls[:, i][None, :] for i in range(4))
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((ax - pose[0]) * ey - (ay - pose[1]) * ex) / den
        s = ((ax - pose[0]) * dy - (ay - pose[1]) * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
    t = np.where(hit, t, np.inf)
    r = t.min(axis=1)
    return np.where(np.isfinite(r), r, 0.0)


def loop_path(steps: int = 64) -> FloatArray:
    """Poses around the pillar: a rounded rectangle, heading along the path."""
    out = []
    for k in range(steps):
        a = 2.0 * math.pi * k / steps
        x = 4.0 + 2.6 * math.cos(a)
        y = 3.0 + 1.9 * math.sin(a)
        out.append((x, y, a + math.pi / 2.0))
    return np.array(out)


def relative(a: FloatArray, b: FloatArray) -> FloatArray:
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], _wrap(b[2] - a[2])])


def compose(a: FloatArray, d: FloatArray) -> FloatArray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1], _wrap(a[2] + d[2])])


def _wrap(t: float) -> float:
    return (t + math.pi) % (2.0 * math.pi) - math.pi


def noisy_odometry(truth: FloatArray, seed: int) -> FloatArray:
    """Odometry with a 4 % rotation scale error, 3 % distance error and per-step noise."""
    rng = np.random.default_rng(seed)
    odom = [truth[0].copy()]
    for a, b in itertools.pairwise(truth):
        d = relative(a, b)
        dist = math.hypot(d[0], d[1])
        d[:2] *= 1.03
        d[2] = d[2] * 1.04 + 0.02 * dist
        d += rng.normal(0.0, [0.01, 0.01, 0.005])
        odom.append(compose(odom[-1], d))
    return np.array(odom)


def scan_angles(beams: int = 180) -> FloatArray:
    return np.linspace(-math.pi, math.pi, beams, endpoint=False)


def loop_error(path: FloatArray, truth: FloatArray) -> float:
    """Error of the relative pose between first and last pose against the truth's."""
    e = relative(path[0], path[-1]) - relative(truth[0], truth[-1])
    return float(math.hypot(e[0], e[1]))


# --------------------------------------------------------------------------- the sim world
# Robots of robotd.sim's world, read through the drivers' own byte codecs (no ptys, no
# daemons), driven round their circle much as the planner does, as fast as the CPU allows.

COMMAND_PERIOD_S = 0.1
FEEDBACK_PERIOD_S = 0.02
SCAN_LATENCY_S = 0.01
"""A revolution's first sample reaches the driver one emulator burst (10 ms) after the world
measured it; a Kobuki packet arrives as it is sent."""


BENCH_SLAM: dict[str, float] = {
    "maxUrange": 5.5,
    "maxRange": 12.0,
    "linearUpdate": 0.15,
    "angularUpdate": 0.15,
    "map_update_interval": 2.0,
    "xmin": -6.0,
    "ymin": -6.0,
    "xmax": 6.0,
    "ymax": 6.0,
}
"""The SLAM settings the benches give a simulated robot (bench/slam.py ``--settings sim``,
bench/soak.py): what the simulator's robots had when the benches were written, kept so that
figures compare from stop to stop. Harsher than the shipped configs (which the simulator
now uses): a filter update every 0.15 m or 0.15 rad, not 1.0 m or 0.5 rad."""


@dataclass
class _Leg:
    """What a robot does now: drive along its arc to ``until`` (radians about the centre,
    counter-clockwise from its start) or turn in place to face ``heading``."""

    kind: str
    target: float
    until_t: float = 0.0


class MissionDriver:
    """The circle mission on the true pose: arcs of ``goals`` steps, and at each goal (with
    ``face_centre``) a turn to face the centre and back, at the controller's speed and turn
    rate; the mission goes on, lap after lap. It departs after standing ``stand_s``, as the
    daemon's planner waits for the gyro's calibration."""

    def __init__(
        self,
        world: World,
        goals: int = 8,
        speed: float = 0.15,
        max_omega: float = 1.5,
        face_centre: bool = True,
        stand_s: float = 0.0,
    ) -> None:
        self.world = world
        self.stand_s = stand_s
        self.goals = goals
        self.face_centre = face_centre
        self.speed = speed
        self.max_omega = max_omega
        n = len(world.names)
        cx, cy = world.scene.center
        self._phase0 = [math.atan2(p.y - cy, p.x - cx) for p in world.start_poses]
        self._travelled = [0.0] * n
        self._last_phase = list(self._phase0)
        self._legs = [_Leg("arc", 2.0 * math.pi / goals) for _ in range(n)]
        self._goal = [1] * n

    def laps(self, i: int) -> int:
        """Circles robot i has completed."""
        return (self._goal[i] - 1) // self.goals

    def command(self, i: int, t: float) -> None:
        if t < self.stand_s:
            self.world.command(i, t, 0.0, 0.0)
            return
        pose = self.world.pose_at(i, t)
        cx, cy = self.world.scene.center
        phase = math.atan2(pose.y - cy, pose.x - cx)
        self._travelled[i] += _wrap(phase - self._last_phase[i])
        self._last_phase[i] = phase
        leg = self._legs[i]
        v = omega = 0.0
        if leg.kind == "arc":
            radius = self.world.scene.circle_radius_m
            d = math.hypot(pose.x - cx, pose.y - cy)
            tangent = phase + math.pi / 2.0
            v = self.speed
            omega = v / radius + 2.0 * (d - radius) + 1.5 * _wrap(tangent - pose.theta)
            if self._travelled[i] >= leg.target and self.face_centre:
                self._legs[i] = _Leg("face", phase + math.pi)
            elif self._travelled[i] >= leg.target:
                self._goal[i] += 1
                self._legs[i] = _Leg("arc", 2.0 * math.pi * self._goal[i] / self.goals)
        elif leg.kind in ("face", "back"):
            err = _wrap(leg.target - pose.theta)
            omega = max(-self.max_omega, min(self.max_omega, 3.0 * err))
            if abs(err) < math.radians(2.0):
                if leg.kind == "face":
                    self._legs[i] = _Leg("pause", phase + math.pi / 2.0, t + 1.0)
                else:
                    self._goal[i] += 1
                    self._legs[i] = _Leg("arc", 2.0 * math.pi * self._goal[i] / self.goals)
        elif t >= leg.until_t:
            self._legs[i] = _Leg("back", leg.target)
        half = omega * self.world.params.drive.wheel_base_m / 2.0
        self.world.command(i, t, (v - half) * 1000.0, (v + half) * 1000.0)


class WorldRobots:
    """Every robot's scans and odometry from a :class:`World`, in the order a daemon gets
    them: odometry at 50 Hz from Kobuki feedback packets (encoders + gyro through
    :class:`DiffDriveOdometry`), scans from RPLidar sample bytes through the driver's
    decoder, revolution assembler and :func:`revolution_to_scan`."""

    def __init__(
        self,
        scene: Scene | str | Path,
        robots: int = 3,
        seed: int = 1,
        use_gyro_heading: bool = True,
        goals: int = 8,
        params: WorldParams | None = None,
        face_centre: bool = True,
        stand_s: float = 0.0,
    ) -> None:
        if not isinstance(scene, Scene):
            scene = scene_named(str(scene))
        self.world = World(scene, robots, seed=seed, params=params)
        self.driver = MissionDriver(self.world, goals, face_centre=face_centre, stand_s=stand_s)
        n = len(self.world.names)
        self._bases = [KobukiEmulator(self.world.base(i), clock=lambda: 0.0) for i in range(n)]
        self._finders = [PacketFinder() for _ in range(n)]
        self._odometry = [DiffDriveOdometry(use_gyro_heading=use_gyro_heading) for _ in range(n)]
        self._decoders = [SampleDecoder() for _ in range(n)]
        self._assemblers = [RevolutionAssembler() for _ in range(n)]
        self.scan_period = 1.0 / self.world.params.lidar.scan_rate_hz

    def truth_in_map(self, i: int, t: float) -> Pose2D:
        """Robot i's true pose at ``t`` in its SLAM map frame (its start pose)."""
        return self.world.start_poses[i].inverse() @ self.world.pose_at(i, t)

    def events(self, duration_s: float) -> Iterator[tuple[int, Odometry | Scan]]:
        """(robot, message) in time order for ``duration_s`` seconds of robot time."""
        n = len(self.world.names)
        periods = (COMMAND_PERIOD_S, FEEDBACK_PERIOD_S, self.scan_period)
        queue = [(0.0013 * i + 0.0007 * kind, kind, i) for i in range(n) for kind in range(3)]
        heapq.heapify(queue)
        while queue:
            t, kind, i = heapq.heappop(queue)
            if t > duration_s:
                return
            heapq.heappush(queue, (t + periods[kind], kind, i))
            if kind == 0:
                self.driver.command(i, t)
            elif kind == 1:
                msg = self._feedback(i, t)
                if msg is not None:
                    yield i, msg
            else:
                for scan in self._revolution(i, t):
                    yield i, scan

    def _feedback(self, i: int, t: float) -> Odometry | None:
        odometry = self._odometry[i]
        for payload in self._finders[i].feed(self._bases[i].packet(t)):
            fb = decode_feedback(payload)
            if fb.core is not None and odometry.update(fb.core, fb.inertia):
                return Odometry(t, odometry.pose, odometry.v, odometry.omega)
        return None

    def _revolution(self, i: int, t: float) -> list[Scan]:
        rev = self.world.revolution(i, t)
        start = np.zeros(rev.angles_deg.shape[0], np.bool_)
        start[:1] = True
        data = encode_samples(start, rev.quality, rev.angles_deg, rev.distances_mm)
        samples = self._decoders[i].feed(data)
        lid = self.world.params.lidar
        return [
            revolution_to_scan(r, 0.0, lid.range_min_m, lid.range_max_m)
            for r in self._assemblers[i].feed(samples, t + SCAN_LATENCY_S)
        ]


# --------------------------------------------------------------------------- own scenes
# Rooms that the shipped scenes (configs/worlds) do not cover, for SLAM's heading: 4-fold
# symmetry, a round room with one small object, a corridor-like hall with the centre off its
# middle, an L-shaped room. Each keeps the objects off the robots' 1.5 m circle.


def _wall(points: list[tuple[float, float]]) -> Polyline:
    return Polyline(type="polyline", label="wall", points=points, closed=True)


def _pillar(label: str, x: float, y: float, size: float = 0.35) -> Box:
    return Box(type="box", label=label, center=(x, y), size=(size, size))


def _scene(
    name: str, description: str, *primitives: Primitive, center: Point = (0.0, 0.0)
) -> Scene:
    return Scene(name, description, None, center, 1.5, -90.0, tuple(primitives))


def _square4() -> Scene:
    pillars = [(2.3, 1.1), (-1.1, 2.3), (-2.3, -1.1), (1.1, -2.3)]  # one, turned by 90° thrice
    return _scene(
        "square4",
        "6.5 m square room, four pillars in 4-fold symmetry about the centre",
        _wall([(-3.25, -3.25), (3.25, -3.25), (3.25, 3.25), (-3.25, 3.25)]),
        *(_pillar(f"pillar_{k + 1}", x, y) for k, (x, y) in enumerate(pillars)),
    )


def _round() -> Scene:
    ring = [(3.2 * math.cos(a), 3.2 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 72, False)]
    return _scene(
        "round_box",
        "round room (3.2 m radius) with only a small box off the circle",
        _wall(ring),
        Box(type="box", label="box_1", center=(0.5, -0.4), size=(0.30, 0.22), angle_deg=15.0),
    )


def _hall() -> Scene:
    return _scene(
        "hall",
        "10 x 4.2 m hall, the centre 2 m off its middle, one pillar far down the hall",
        _wall([(-3.0, -2.1), (7.0, -2.1), (7.0, 2.1), (-3.0, 2.1)]),
        _pillar("pillar_1", 5.5, 0.8),
        center=(0.2, 0.0),
    )


def _l_room() -> Scene:
    return _scene(
        "l_room",
        "L-shaped room: 7 x 4 m with a 3.5 x 3 m wing, a chair inside the circle",
        _wall([(-2.5, -2.2), (4.5, -2.2), (4.5, 1.8), (1.0, 1.8), (1.0, 4.8), (-2.5, 4.8)]),
        Chair(type="chair", label="chair_1", center=(0.4, 0.5), angle_deg=10.0),
    )


OWN_SCENES = {s.name: s for s in (_square4(), _round(), _hall(), _l_room())}


def scene_named(name: str) -> Scene:
    """One of :data:`OWN_SCENES`, or a scene of configs/worlds."""
    return OWN_SCENES[name] if name in OWN_SCENES else load_scene(name)


@dataclass
class SlamRun:
    """One robot's SLAM on a world mission: the error of the pose it published at every
    scan (translation m, heading deg) against the truth, and the filter's CPU time."""

    trans: list[float]
    rot_deg: list[float]
    cpu_s: float = 0.0
    updates: int = 0


def run_slam(world: WorldRobots, fronts: list[SlamFrontEnd], duration_s: float) -> list[SlamRun]:
    """Feed every robot's front end as the plugin does (odometry, then each scan: its pose
    from the last update, then the filter step) for ``duration_s`` of robot time after the
    robots' stand (not scored: the pose of a robot standing still is no test)."""
    runs = [SlamRun([], []) for _ in fronts]
    stand_s = world.driver.stand_s
    for i, msg in world.events(stand_s + duration_s):
        front = fronts[i]
        if isinstance(msg, Odometry):
            front.add_odometry(msg)
            continue
        scan = front.prepare(msg)
        if scan is None:
            continue
        est = front.pose(scan.odom)
        if est is not None and msg.stamp >= stand_s:
            truth = world.truth_in_map(i, msg.stamp)
            runs[i].trans.append(math.hypot(est.x - truth.x, est.y - truth.y))
            runs[i].rot_deg.append(abs(math.degrees(_wrap(est.theta - truth.theta))))
        c0 = time.process_time()
        front.step(scan)
        runs[i].cpu_s += time.process_time() - c0
    for run, front in zip(runs, fronts, strict=True):
        run.updates = front.filter.processed
    return runs
