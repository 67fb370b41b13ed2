"""What a robot and a station tell each other: the bodies of the operator link and their
wire forms (the handshake is in :mod:`robotd.net.wire.sessions`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from robotd.frames import Pose2D
from robotd.messages import OccupancyGrid
from robotd.net.wire.base import (
    SESSION_BYTES,
    InvalidMessage,
    Limits,
    MsgType,
    _angles,
    _bin,
    _bool,
    _float,
    _int,
    _list,
    _name,
    _opt_float,
    _opt_pose,
    _pose,
    _text,
    _xy,
)

MAX_SCAN_SAMPLES = 8192
MAX_FAULTS = 16
MAX_SPEED = 10.0
"""Largest |v| (m/s) or |ω| (rad/s) a teleop or goal frame may carry: garbage beyond; the
robot clamps what it accepts to its base's own limits."""
ROBOT_MESSAGES = frozenset(
    {MsgType.WELCOME, MsgType.REPORT, MsgType.SCAN, MsgType.MAP, MsgType.ACK}
)
COMMANDS = frozenset(
    {
        MsgType.SUBSCRIBE,
        MsgType.CENTER_CMD,
        MsgType.GOAL_CMD,
        MsgType.STOP_CMD,
        MsgType.TELEOP_CMD,
    }
)


@dataclass(frozen=True, slots=True)
class Welcome:
    """The robot's first frame on the link's key: it echoes the station's nonce (its hello's
    ``session``), which proves the robot holds the operator's key, now."""

    nonce: bytes


@dataclass(frozen=True, slots=True)
class PeerLink:
    """A robot's view of one peer: seconds since its last state (None: never heard)."""

    age_s: float | None
    connected: bool


@dataclass(frozen=True, slots=True)
class Mission:
    """The planner's progress: plan goals reached of total, done, and why it gave up."""

    reached: int
    total: int
    completed: bool
    gave_up: str = ""


@dataclass(frozen=True, slots=True)
class Report:
    """What a robot tells the station every ``operator.status_period_s``.

    ``center`` is in the robot's map frame, ``pose`` is base_link in the map frame,
    ``depart`` the depart point in the centre frame (§3.2, Fig. 3.10); ``d`` and ``theta``
    its place on its circle (eqs. 3.1-3.2), None while unknown. ``merge_current`` is the
    merge in use (each merged peer's rotation into our centre frame, radians).
    """

    seq: int
    nav_state: str
    d: float | None
    theta: float | None
    goal_id: int
    reason: str
    center: tuple[float, float] | None
    pose: Pose2D | None
    depart: Pose2D | None
    slam_updates: int
    slam_dropped: int
    map_version: int | None
    merge_current: dict[str, float] | None
    merges_tried: int
    merge_accepted: bool | None
    depart_owner: str | None
    mission: Mission | None
    peers: dict[str, PeerLink]
    faults: tuple[str, ...]
    teleop: bool


@dataclass(frozen=True, eq=False, slots=True)
class ScanReport:
    """A lidar revolution for display: ranges in millimetres (0: no return), spread evenly
    from ``start_angle`` to ``end_angle`` (base_link, radians) as Foxglove draws them."""

    seq: int
    start_angle: float
    end_angle: float
    range_max: float
    ranges_mm: bytes
    """uint16 little-endian, one per sample."""


@dataclass(frozen=True, slots=True)
class Ack:
    """The robot's answer to the command numbered ``seq``: done, or refused and why."""

    seq: int
    ok: bool
    error: str = ""


@dataclass(frozen=True, slots=True)
class Subscribe:
    """What the station wants beyond the reports: maps (each new version) and scans."""

    seq: int
    maps: bool
    scans: bool


@dataclass(frozen=True, slots=True)
class CenterCommand:
    """Set the scene centre, in the robot's map frame (the report's clicked point)."""

    seq: int
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class GoalCommand:
    """Go to (d, θ) about the centre (§3.2.1); θ in radians from the depart point."""

    seq: int
    d: float
    theta: float
    speed: float | None = None
    direction: int = 0


@dataclass(frozen=True, slots=True)
class StopCommand:
    """Drop the goal and the plan, stop teleoperation, hold still."""

    seq: int


@dataclass(frozen=True, slots=True)
class TeleopCommand:
    """Body velocities from the operator's teleop panel (the mux's TELEOP slot)."""

    seq: int
    v: float
    omega: float


OperatorCommand = Subscribe | CenterCommand | GoalCommand | StopCommand | TeleopCommand
"""What a station sends a robot after its hello."""
RobotMessage = Welcome | Report | ScanReport | OccupancyGrid | Ack
"""What a robot sends a station (a map goes out as a CompressedMap)."""


def _report_wire(r: Report) -> list[Any]:
    mission = (
        None
        if r.mission is None
        else [r.mission.reached, r.mission.total, r.mission.completed, r.mission.gave_up]
    )
    return [
        r.seq,
        [r.nav_state, r.d, r.theta, r.goal_id, r.reason],
        [
            None if r.center is None else [float(r.center[0]), float(r.center[1])],
            _pose(r.pose),
            _pose(r.depart),
        ],
        [r.slam_updates, r.slam_dropped, r.map_version],
        [
            None
            if r.merge_current is None
            else {str(k): float(v) for k, v in r.merge_current.items()},
            r.merges_tried,
            r.merge_accepted,
            r.depart_owner,
        ],
        mission,
        {name: [link.age_s, link.connected] for name, link in r.peers.items()},
        list(r.faults),
        r.teleop,
    ]


def _report_of(v: Any, limits: Limits) -> Report:
    seq, nav, where, slam, merge, mission, peers, faults, teleop = _list(v, "report", 9)
    state, d, theta, goal_id, reason = _list(nav, "report.nav", 5)
    center, pose, depart = _list(where, "report.frames", 3)
    updates, dropped, map_version = _list(slam, "report.slam", 3)
    current, tried, accepted, owner = _list(merge, "report.merge", 4)
    m = None
    if mission is not None:
        reached, total, completed, gave_up = _list(mission, "report.mission", 4)
        m = Mission(
            _int(reached, "report.mission.reached"),
            _int(total, "report.mission.total"),
            _bool(completed, "report.mission.completed"),
            _text(gave_up, "report.mission.gave_up"),
        )
    if not isinstance(peers, dict) or len(peers) > limits.max_entries:
        raise InvalidMessage(f"report.peers: at most {limits.max_entries} entries")
    links = {}
    for name, link in peers.items():
        age, connected = _list(link, "report.peers[]", 2)
        links[_name(name, "report.peers key")] = PeerLink(
            _opt_float(age, "report.peers[].age_s", 1.0e9), _bool(connected, "report.peers[]")
        )
    if not isinstance(faults, list) or len(faults) > MAX_FAULTS:
        raise InvalidMessage(f"report.faults: a list of at most {MAX_FAULTS}")
    if accepted is not None:
        _bool(accepted, "report.merge.accepted")
    return Report(
        seq=_int(seq, "report.seq"),
        nav_state=_text(state, "report.nav.state"),
        d=_opt_float(d, "report.nav.d", limits.bounds.max_coord_m),
        theta=_opt_float(theta, "report.nav.theta", 1.0e3),
        goal_id=_int(goal_id, "report.nav.goal_id"),
        reason=_text(reason, "report.nav.reason"),
        center=None if center is None else _xy(center, "report.center", limits),
        pose=_opt_pose(pose, "report.pose", limits),
        depart=_opt_pose(depart, "report.depart", limits),
        slam_updates=_int(updates, "report.slam.updates"),
        slam_dropped=_int(dropped, "report.slam.dropped"),
        map_version=None if map_version is None else _int(map_version, "report.map_version"),
        merge_current=None if current is None else _angles(current, "report.merge", limits),
        merges_tried=_int(tried, "report.merge.tried"),
        merge_accepted=accepted,
        depart_owner=None if owner is None else _name(owner, "report.merge.depart_owner"),
        mission=m,
        peers=links,
        faults=tuple(_text(f, "report.faults[]") for f in faults),
        teleop=_bool(teleop, "report.teleop"),
    )


def _scan_of(v: Any, limits: Limits) -> ScanReport:
    seq, start, end, range_max, ranges = _list(v, "scan", 5)
    if not isinstance(ranges, bytes) or len(ranges) % 2 or len(ranges) > 2 * MAX_SCAN_SAMPLES:
        raise InvalidMessage(f"scan.ranges: uint16 samples, at most {MAX_SCAN_SAMPLES}")
    top = _float(range_max, "scan.range_max", 1.0e3)
    if top <= 0.0:
        raise InvalidMessage("scan.range_max must be positive")
    return ScanReport(
        _int(seq, "scan.seq"),
        _float(start, "scan.start_angle", 1.0e3),
        _float(end, "scan.end_angle", 1.0e3),
        top,
        ranges,
    )


def _ack_of(v: Any, limits: Limits) -> Ack:
    seq, ok, error = _list(v, "ack", 3)
    return Ack(_int(seq, "ack.seq"), _bool(ok, "ack.ok"), _text(error, "ack.error"))


def _welcome_of(v: Any, limits: Limits) -> Welcome:
    (nonce,) = _list(v, "welcome", 1)
    return Welcome(_bin(nonce, "welcome.nonce", SESSION_BYTES))


def _subscribe_of(v: Any, limits: Limits) -> Subscribe:
    seq, maps, scans = _list(v, "subscribe", 3)
    return Subscribe(
        _int(seq, "subscribe.seq"), _bool(maps, "subscribe.maps"), _bool(scans, "subscribe.scans")
    )


def _center_of(v: Any, limits: Limits) -> CenterCommand:
    seq, x, y = _list(v, "center", 3)
    return CenterCommand(_int(seq, "center.seq"), *_xy([x, y], "center", limits))


def _goal_of(v: Any, limits: Limits) -> GoalCommand:
    seq, d, theta, speed, direction = _list(v, "goal", 5)
    return GoalCommand(
        _int(seq, "goal.seq"),
        _float(d, "goal.d", limits.bounds.max_coord_m),  # the robot checks its own reach
        _float(theta, "goal.theta", 1.0e3),
        _opt_float(speed, "goal.speed", MAX_SPEED),
        _int(direction, "goal.direction", -1, 1),
    )


def _stop_of(v: Any, limits: Limits) -> StopCommand:
    (seq,) = _list(v, "stop", 1)
    return StopCommand(_int(seq, "stop.seq"))


def _teleop_of(v: Any, limits: Limits) -> TeleopCommand:
    seq, lin, ang = _list(v, "teleop", 3)
    return TeleopCommand(
        _int(seq, "teleop.seq"),
        _float(lin, "teleop.v", MAX_SPEED),
        _float(ang, "teleop.omega", MAX_SPEED),
    )


_OPERATOR_DECODERS: dict[int, Any] = {
    MsgType.WELCOME: _welcome_of,
    MsgType.REPORT: _report_of,
    MsgType.SCAN: _scan_of,
    MsgType.ACK: _ack_of,
    MsgType.SUBSCRIBE: _subscribe_of,
    MsgType.CENTER_CMD: _center_of,
    MsgType.GOAL_CMD: _goal_of,
    MsgType.STOP_CMD: _stop_of,
    MsgType.TELEOP_CMD: _teleop_of,
}
"""Validators of the operator link's bodies, by type: the wire form in, the body out."""


def _operator_wire(body: object) -> list[Any] | None:
    """The wire form of an operator link body, or None for another body."""
    if isinstance(body, Welcome):
        return [body.nonce]
    if isinstance(body, Report):
        return _report_wire(body)
    if isinstance(body, ScanReport):
        return [body.seq, body.start_angle, body.end_angle, body.range_max, body.ranges_mm]
    if isinstance(body, Ack):
        return [body.seq, body.ok, body.error]
    if isinstance(body, Subscribe):
        return [body.seq, body.maps, body.scans]
    if isinstance(body, CenterCommand):
        return [body.seq, body.x, body.y]
    if isinstance(body, GoalCommand):
        return [body.seq, body.d, body.theta, body.speed, body.direction]
    if isinstance(body, StopCommand):
        return [body.seq]
    if isinstance(body, TeleopCommand):
        return [body.seq, body.v, body.omega]
    return None
