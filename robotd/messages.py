"""The messages plugins exchange on the bus, and the typed topics that carry them.

Messages are frozen dataclasses: a subscriber may keep one as long as it likes, and nobody
can change it under its feet. Arrays inside them are treated as read-only by convention
(producers hand over fresh arrays and never touch them again).

Times are ``time.monotonic()`` seconds on the robot (``stamp``); clocks of different robots
are never compared.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from robotd.arrays import BoolArray, FloatArray, Int8Array, UInt8Array
from robotd.bus import Topic
from robotd.frames import FrameTree, Pose2D


@dataclass(frozen=True, eq=False)
class Scan:
    """One lidar revolution in the robot frame (base_link): angles counter-clockwise, radians.

    ``valid`` is False for samples the device flagged invalid (distance 0) or that fall
    outside [range_min, range_max]; their ``ranges`` entry is meaningless.
    """

    stamp: float
    angles: FloatArray
    ranges: FloatArray
    valid: BoolArray
    quality: UInt8Array
    range_min: float
    range_max: float
    scan_time: float  # seconds one revolution took

    def __len__(self) -> int:
        return int(self.angles.shape[0])

    def points(self) -> FloatArray:
        """Valid returns as (N, 2) points in base_link."""
        a, r = self.angles[self.valid], self.ranges[self.valid]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


@dataclass(frozen=True, slots=True)
class Odometry:
    """Dead-reckoned pose of base_link in the odom frame, and the body velocities.

    ``epoch`` names the odom frame: it stays the same for as long as the pose is continuous
    (across a reopened link, and across a daemon restart while the base stayed powered) and
    changes whenever the driver had to start the odom frame afresh, so a consumer that
    remembers a pose in odom knows whether it still means the same place.
    """

    stamp: float
    pose: Pose2D
    v: float
    omega: float
    epoch: int = 0


class BumperBits(enum.IntFlag):
    RIGHT = 0x01
    CENTRE = 0x02
    LEFT = 0x04


class WheelDropBits(enum.IntFlag):
    RIGHT = 0x01
    LEFT = 0x02


class CliffBits(enum.IntFlag):
    RIGHT = 0x01
    CENTRE = 0x02
    LEFT = 0x04


NO_BUMPER = BumperBits(0)
NO_CLIFF = CliffBits(0)
NO_WHEEL_DROP = WheelDropBits(0)


@dataclass(frozen=True, slots=True)
class Bumper:
    """Contact and floor sensors of the base, as of one feedback packet."""

    stamp: float
    bumper: BumperBits = NO_BUMPER
    cliff: CliffBits = NO_CLIFF
    wheel_drop: WheelDropBits = NO_WHEEL_DROP

    @property
    def pressed(self) -> bool:
        return bool(self.bumper)

    @property
    def hazard(self) -> bool:
        """Anything that must stop the base."""
        return bool(self.bumper or self.cliff or self.wheel_drop)


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """ROS ``nav_msgs/OccupancyGrid`` conventions: int8, -1 unknown, 0..100 occupancy,
    ``origin`` = pose of cell (0, 0)'s corner in the map frame, row-major, rows along +y.

    ``version`` increases whenever the producer's map changed, so consumers can skip work.
    """

    stamp: float
    resolution: float
    origin: Pose2D
    data: Int8Array
    version: int = 0

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])


@dataclass(frozen=True, slots=True)
class PoseStamped:
    """A pose of ``child`` in ``frame`` (SLAM publishes base_link in map)."""

    stamp: float
    pose: Pose2D
    frame: str = "map"
    child: str = "base_link"


@dataclass(frozen=True, slots=True)
class SceneCenter:
    """The operator's scene centre, in the map frame (the report's clicked point)."""

    stamp: float
    x: float
    y: float


@dataclass(frozen=True, eq=False)
class PeerState:
    """What a peer told us last, validated (§3.2.3): its map, centre and poses.

    ``center`` is in the peer's map frame; ``pose`` and ``depart`` are in the peer's centre
    frame. ``received`` is our monotonic clock when it arrived; so are the ``stamp`` of
    ``map`` and ``merge`` (the peer's clock is never used). ``merge`` is the peer's latest
    merge result. ``bytes_in``/``bytes_out`` count the traffic with this peer so far.
    """

    name: str
    received: float
    seq: int
    center: tuple[float, float] | None
    pose: Pose2D | None
    depart: Pose2D | None
    map: OccupancyGrid | None
    connected: bool = True
    merge: MergeResult | None = None
    bytes_in: int = 0
    bytes_out: int = 0

    def age(self, now: float) -> float:
        return now - self.received


@dataclass(frozen=True, slots=True)
class MergeResult:
    """A merge hypothesis about the shared centre (§3.3).

    ``rotations`` maps a peer name to the angle (radians, counter-clockwise) that brings the
    peer's centre frame into ours: ``p_ours = R(angle) p_peer`` about the centre.
    ``accepted`` is the verdict on this hypothesis; ``current`` is the merge the robot uses
    now (the last accepted one still standing), which a rejection never unsets.
    """

    stamp: float
    accepted: bool
    rotations: dict[str, float]
    scores: dict[str, float]
    method: str
    order: str
    compute_ms: float
    current: dict[str, float] | None = None
    depart_owner: str | None = None


class VelocitySource(enum.IntEnum):
    """Priorities of the velocity mux: a higher value wins."""

    CONTROLLER = 10
    TELEOP = 20
    SAFETY = 30


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """Body velocities for the base: v (m/s) forward, omega (rad/s) counter-clockwise."""

    stamp: float
    v: float
    omega: float
    source: VelocitySource = VelocitySource.CONTROLLER

    @classmethod
    def stop(cls, stamp: float, source: VelocitySource = VelocitySource.SAFETY) -> VelocityCommand:
        return cls(stamp, 0.0, 0.0, source)


@dataclass(frozen=True, slots=True)
class NavGoal:
    """A target position on the circles (§3.2.1): distance to the centre and angle θ from
    the depart point (radians, the report's sign rule). ``speed`` sets |v| along the circle;
    ``direction`` +1 goes counter-clockwise (θ increasing), -1 clockwise, 0 the shorter way.

    ``depart_bearing`` pins the depart point θ is measured from (its bearing about the
    centre, in the centre frame) when the sender knows it; None means the depart in use
    when navigation takes the goal. Either way the goal is a fixed place from then on: a
    depart point adopted later (§3.2.4) does not move it.
    """

    stamp: float
    d: float
    theta: float
    speed: float | None = None
    direction: int = 0
    goal_id: int = 0
    depart_bearing: float | None = None


class NavState(enum.Enum):
    IDLE = "idle"
    MOVING = "moving"
    WAITING = "waiting"
    """Holding still, goal kept, for something that passes by itself: a blind lidar, a stale
    pose or odometry, a robot ahead. Not an obstacle: the planner does not detour."""
    REACHED = "reached"
    BLOCKED = "blocked"
    """An obstacle (or a refused goal): the goal is dropped, the planner decides."""
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class NavStatus:
    """Navigation's state every control period; ``reason`` is "kind: detail" (the kind, as
    "blind" or "robot", names the condition in logs). ``obstacle_side``, while BLOCKED by
    what the lidar saw: +1 it lies outwards of the robot, −1 towards the centre, 0 straight
    ahead or unknown (the planner detours on the other side first)."""

    stamp: float
    state: NavState
    d: float = math.nan
    theta: float = math.nan
    goal_id: int = 0
    reason: str = ""
    obstacle_side: int = 0


@dataclass(frozen=True, slots=True)
class DeviceStatus:
    """A driver's link state; the daemon is READY once every device is up."""

    stamp: float
    device: str
    up: bool
    detail: str = ""


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """What the safety layer did and why (bumper press, cliff, wheel drop)."""

    stamp: float
    kind: str
    detail: str = ""
    active: bool = True


@dataclass(frozen=True, slots=True)
class Frames:
    """A snapshot of the robot's frame tree (Fig. 3.10)."""

    stamp: float
    tree: FrameTree = field(default_factory=FrameTree)


# The topics. One name, one message type.
SCAN: Topic[Scan] = Topic("scan", Scan)
ODOM: Topic[Odometry] = Topic("odom", Odometry)
BUMPER: Topic[Bumper] = Topic("bumper", Bumper)
POSE: Topic[PoseStamped] = Topic("pose", PoseStamped)
MAP: Topic[OccupancyGrid] = Topic("map", OccupancyGrid)
CENTER: Topic[SceneCenter] = Topic("center", SceneCenter)
PEER_STATE: Topic[PeerState] = Topic("peer_state", PeerState)
MERGE: Topic[MergeResult] = Topic("merge", MergeResult)
CMD_VEL: Topic[VelocityCommand] = Topic("cmd_vel", VelocityCommand)
BASE_CMD: Topic[VelocityCommand] = Topic("base_cmd", VelocityCommand)
NAV_GOAL: Topic[NavGoal] = Topic("nav_goal", NavGoal)
NAV_STATUS: Topic[NavStatus] = Topic("nav_status", NavStatus)
DEVICE: Topic[DeviceStatus] = Topic("device", DeviceStatus)
SAFETY: Topic[SafetyEvent] = Topic("safety", SafetyEvent)
FRAMES: Topic[Frames] = Topic("frames", Frames)


@dataclass(frozen=True, slots=True)
class NavStop:
    """The operator's stop (``robotd ctl stop``): drop the goal and the planner's sequence,
    and hold still until a new goal arrives."""

    stamp: float
    reason: str = "operator"


@dataclass(frozen=True, slots=True)
class SlamStatus:
    """SLAM is done with the scan stamped ``stamp``: ``pose`` is its estimate there
    (base_link in map), ``processed`` whether the filter updated on it (else it moved too
    little); ``updates`` and ``dropped`` count filter updates and scans skipped while busy.
    Replay waits for one per scan, which is what makes it deterministic."""

    stamp: float
    pose: Pose2D
    processed: bool
    updates: int
    dropped: int
    neff: float = math.nan


@dataclass(frozen=True, slots=True)
class MissionStatus:
    """The planner's mission (``robotd ctl status``, recordings): plan goals reached of
    total, detours begun, and how it ended: ``completed``, or ``gave_up`` with why ("" while
    it has not). ``started`` and ``finished`` are this robot's monotonic clock (the mission
    survives a daemon restart, so they may predate this process); None until then."""

    stamp: float
    goals_reached: int
    goals_total: int
    detours: int = 0
    completed: bool = False
    gave_up: str = ""
    started: float | None = None
    finished: float | None = None

    def time_s(self, now: float) -> float | None:
        """Seconds from the start to the end of the mission (or to ``now`` while it runs)."""
        if self.started is None:
            return None
        end = self.finished if self.finished is not None else now
        return max(0.0, end - self.started)


@dataclass(frozen=True, slots=True)
class Rejections:
    """Inputs a plugin refused since it started, counted by origin and reason (``robotd ctl
    status`` shows them): the origin is a peer's name, or ``unauthenticated`` for
    connections that never said who they are. Published when the counts change."""

    stamp: float
    counts: dict[str, dict[str, int]]


@dataclass(frozen=True, slots=True)
class OperatorLinks:
    """The operator link's state (``robotd ctl status``): the stations attached now, the
    commands taken since the start by kind, and ``send_cpu_s``, the CPU seconds spent on
    what the robot sends them (reports, scans, maps: built, compressed, sealed, written),
    which is what a station costs the robot. Published on attach and detach, and each
    second while a station is attached."""

    stamp: float
    stations: tuple[str, ...]
    commands: dict[str, int]
    send_cpu_s: float


@dataclass(frozen=True, slots=True)
class GyroStatus:
    """The base's gyro bias, learned while its wheels stand (robotd/drivers/kobuki/gyro.py):
    ``learned_s`` seconds of standing behind it, ``calibrated`` once that reached the base's
    ``gyro_calibration_s`` (a mission departs only then). Published on each change of
    ``calibrated`` and every second."""

    stamp: float
    bias_rad_s: float
    learned_s: float
    calibrated: bool


NAV_STOP: Topic[NavStop] = Topic("nav_stop", NavStop)
SLAM_STATUS: Topic[SlamStatus] = Topic("slam_status", SlamStatus)
PEERS_REJECTED: Topic[Rejections] = Topic("peers_rejected", Rejections)
MERGE_REJECTED: Topic[Rejections] = Topic("merge_rejected", Rejections)
MISSION: Topic[MissionStatus] = Topic("mission", MissionStatus)
OPERATOR_LINKS: Topic[OperatorLinks] = Topic("operator_links", OperatorLinks)
GYRO: Topic[GyroStatus] = Topic("gyro", GyroStatus)
