"""The robot's configuration: pydantic models, one section per plugin, loaded from YAML.

Every model forbids unknown keys, so a typo is an error rather than a silently ignored
setting. ``ROBOTD_<SECTION>__<FIELD>=value`` environment variables override the file (the
value is parsed as YAML, so ``ROBOTD_NET__PEERS='[]'`` works). Errors come back as
``FILE: dotted.path: message`` lines (:class:`ConfigError`), which the CLI prints before it
exits with status 78 (EX_CONFIG) so that systemd does not restart a daemon that cannot work.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from robotd.limits import config_problems

EX_CONFIG = 78


class Section(BaseModel):
    """A config section: unknown keys are errors and every float is finite (NaN or ±inf
    from YAML's ``.nan``/``.inf`` or an environment override never reaches a plugin)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LidarConfig(Section):
    port: str = "/dev/rplidar"
    baud: int = Field(115200, gt=0)
    model: Literal["A1", "A2", "A3"] = "A1"
    mount_x: float = 0.0
    """Lidar position on the base, metres forward of base_link."""
    mount_y: float = 0.0
    mount_yaw_deg: float = 0.0
    """Yaw of the lidar's 0° direction in base_link, counter-clockwise degrees."""
    range_min: float = Field(0.15, ge=0.0)
    range_max: float = Field(12.0, gt=0.0)
    motor_pwm: int = Field(660, ge=0, le=1023)
    scan_mode: Literal["standard", "express"] = "standard"
    """SCAN (5-byte samples) or legacy EXPRESS_SCAN (84-byte capsules, fw ≥ 1.17)."""
    sample_timeout_s: float = Field(1.0, gt=0.0)
    """No sample for this long: re-check health, restart the scan (§1.10 step 4)."""
    request_timeout_s: float = Field(1.0, gt=0.0)
    """No answer to a request for this long: the link is stalled, reopen the port."""
    reconnect_max_s: float = Field(5.0, gt=0.0)


class BaseConfig(Section):
    port: str = "/dev/kobuki"
    baud: int = Field(115200, gt=0)
    deadman_s: float = Field(0.6, gt=0.0)
    """Stop the base when no fresh velocity command arrived for this long."""
    link_timeout_s: float = Field(0.1, gt=0.0)
    """Not alive (send nothing) after this long without a valid packet, as kobuki_core."""
    reopen_after_s: float = Field(1.0, gt=0.0)
    """Close and reopen the port after this long without a valid packet."""
    max_v: float = Field(0.7, gt=0.0)
    max_omega: float = Field(math.pi, gt=0.0)
    use_gyro_heading: bool = True
    reconnect_max_s: float = Field(5.0, gt=0.0)
    limit_acceleration: bool = True
    """Ramp velocity commands like kobuki_core's limiter; a full stop and the safety layer's
    commands are never ramped."""
    linear_accel: float = Field(0.5, gt=0.0)
    """m/s² while |v| grows (kobuki_core's AccelerationLimiter defaults, here and below)."""
    linear_decel: float = Field(0.6, gt=0.0)
    """m/s² while |v| shrinks."""
    angular_accel: float = Field(3.5, gt=0.0)
    """rad/s² while |ω| grows."""
    angular_decel: float = Field(4.2, gt=0.0)
    """rad/s² while |ω| shrinks."""


class DevicesConfig(Section):
    lidar: LidarConfig = LidarConfig()
    base: BaseConfig = BaseConfig()


class SlamConfig(Section):
    """gmapping with slam_gmapping's parameter names and defaults (ROS wiki)."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, populate_by_name=True
    )

    particles: int = Field(30, ge=1, le=1000)
    delta: float = Field(0.05, gt=0.0)
    xmin: float = -10.0
    ymin: float = -10.0
    xmax: float = 10.0
    ymax: float = 10.0
    maxUrange: float = Field(8.0, gt=0.0)
    maxRange: float = Field(12.0, gt=0.0)
    sigma: float = 0.05
    kernelSize: int = Field(1, ge=0)
    lstep: float = 0.05
    astep: float = 0.05
    iterations: int = Field(5, ge=0)
    lsigma: float = 0.075
    ogain: float = 3.0
    lskip: int = Field(0, ge=0)
    minimumScore: float = 0.0
    srr: float = 0.1
    srt: float = 0.2
    str: float = 0.1
    stt: float = 0.2
    linearUpdate: float = 1.0
    angularUpdate: float = 0.5
    temporalUpdate: float = -1.0
    resampleThreshold: float = 0.5
    llsamplerange: float = 0.01
    llsamplestep: float = 0.01
    lasamplerange: float = 0.005
    lasamplestep: float = 0.005
    occ_thresh: float = 0.25
    map_update_interval: float = Field(5.0, gt=0.0)
    seed: int = 0
    angularOdometryReliability: float = Field(0.0, ge=0.0)
    """gmapping's weight exp(-a dtheta^2) on a match straying from the odometry's heading
    (off, as in slam_gmapping)."""
    linearOdometryReliability: float = Field(0.0, ge=0.0)
    """The same for the distance from the odometry's position (off)."""
    gyro_stt: float = Field(0.01, ge=0.0)
    """Heading noise per radian turned when the odometry's heading is the gyro's
    (``devices.base.use_gyro_heading``); replaces stt and srt, which model wheel slip."""
    gyro_drift: float = Field(0.001, ge=0.0)
    """Heading drift of that gyro, radians per second (standard deviation)."""


class ControllerConfig(Section):
    """Gains and tolerances of the circular controller, eqs. 3.1-3.8."""

    rate_hz: float = Field(10.0, gt=0.0)
    speed: float = Field(0.15, gt=0.0)
    """|v| along the circle, m/s (a goal may override it)."""
    min_speed: float = Field(0.02, gt=0.0)
    """Floor of the slow-down ramp before a target, m/s."""
    approach_gain: float = Field(1.0, gt=0.0)
    """Slow-down ramp: |v| <= approach_gain · remaining distance (1/s)."""
    p_or: float = Field(1.5, gt=0.0)
    """Orientation gain P_or of eq. 3.2 (1/s)."""
    p_dist: float = Field(5.0, gt=0.0)
    """Distance gain P_dist of eq. 3.4 (rad/s per metre)."""
    i_dist: float = Field(0.5, ge=0.0)
    """Integral gain I_dist of eq. 3.4, on Σ ε·Δt (rad/s per metre·second)."""
    i_limit: float = Field(1.0, gt=0.0)
    """Anti-windup: |I_dist · Σε| never exceeds this (rad/s)."""
    p_radius: float = Field(1.5, gt=0.0)
    """Gain P_radius of eq. 3.8 (1/s)."""
    radius_speed: float = Field(0.1, gt=0.0)
    align_tol_deg: float = Field(5.0, gt=0.0)
    """A radius change drives forward once |β| is below this (eqs. 3.6-3.7)."""
    orient_tol_deg: float = Field(2.0, gt=0.0)
    """At the target, the camera faces the centre to within this (|α|, eq. 3.1)."""
    d_tol: float = Field(0.03, gt=0.0)
    """A radius change ends within this of d_target, metres."""
    theta_tol_deg: float = Field(0.25, gt=0.0)
    """A move along the circle ends within this of θ_target."""
    passed_tol_deg: float = Field(20.0, ge=0.0, lt=180.0)
    """A goal this far behind the robot along its imposed direction has been passed (it is
    reached), not a lap ahead: a goal re-sent just after the robot went by, a robot that
    came back a little off where it stopped."""
    max_omega: float = Field(1.5, gt=0.0)
    pose_timeout_s: float = Field(0.75, gt=0.0)
    """No motion at all (turning included) while SLAM's latest pose is older than this."""
    odom_timeout_s: float = Field(0.5, gt=0.0)
    """No motion at all while the base's latest odometry is older than this."""


class GuardsConfig(Section):
    """The obstacle guards of §3.2.2."""

    robot_radius: float = Field(0.18, gt=0.0)
    margin: float = Field(0.05, ge=0.0)
    erode_cells: int = Field(2, ge=1)
    """Side of the square erosion element, cells: 2 drops lone cells and one-cell specks
    but keeps walls two cells thick; 1 keeps every occupied cell."""
    occupied_threshold: int = Field(65, ge=0, le=100)
    lookahead: float = Field(0.1, gt=0.0)
    """The map guard checks the inflated cell this far along the motion."""
    sector_deg: float = Field(90.0, gt=0.0, le=360.0)
    """Full width of the lidar guard's sector around the motion direction; ±45° spans
    ±0.2 m at 0.3 m, about the base's width, so a Turtlebot in the way shows its shafts."""
    sector_range: float = Field(0.5, gt=0.0)
    sector_min_points: int = Field(3, ge=1)
    flank_deg: float = Field(180.0, gt=0.0, le=360.0)
    """Full width of the close flank check: the whole half-plane the robot moves into."""
    flank_range: float = Field(0.30, gt=0.0)
    """Returns this close (from the lidar) anywhere in the flank sector block motion too:
    a robot parked beside the path touches the base's side, outside the narrow sector."""
    scan_timeout_s: float = Field(0.3, gt=0.0)
    """Blind: no revolution ended for this long (beyond the last one's end), the robot
    holds still, turning included, and waits for the lidar (not an obstacle: no detour)."""


class SafetyConfig(Section):
    backoff_distance: float = Field(0.10, ge=0.0)
    backoff_speed: float = Field(0.1, gt=0.0)
    odom_timeout_s: float = Field(0.5, gt=0.0)
    """A back-off measures its distance on odometry no older than this; otherwise it
    reverses only for the nominal time (distance / speed)."""
    mux_rate_hz: float = Field(20.0, gt=0.0)
    """The mux re-sends its winner at this rate (feeds the base's deadman)."""
    safety_timeout_s: float = Field(0.5, gt=0.0)
    teleop_timeout_s: float = Field(0.5, gt=0.0)
    controller_timeout_s: float = Field(0.5, gt=0.0)


class TrafficConfig(Section):
    """Robots that share the circles (robotd/nav/traffic.py): spacing and waiting."""

    spacing: float = Field(0.8, gt=0.0)
    """Arc (centre to centre, metres) kept behind a robot ahead on the same circle, and
    kept clear around the point where a radius change joins a circle; at most 3/4 of the
    circumference shared out among the robots on it, so a ring of waits cannot close."""
    follow_gain: float = Field(0.5, gt=0.0)
    """|v| at most this times the room left before the spacing (1/s): a smooth follower."""
    peer_timeout_s: float = Field(6.0, gt=0.0)
    """A peer whose last position is older than this is unknown (the guards still see it)."""
    parked_s: float = Field(20.0, gt=0.0)
    """A peer that has not moved for this long is an obstacle like any other: the robot
    stops waiting for it and the planner detours around it."""
    still_m: float = Field(0.05, gt=0.0)
    """Moving less than this between reports is standing still (SLAM jitter is below it)."""


class NavConfig(Section):
    controller: ControllerConfig = ControllerConfig()
    guards: GuardsConfig = GuardsConfig()
    safety: SafetyConfig = SafetyConfig()
    traffic: TrafficConfig = TrafficConfig()
    center: tuple[float, float] | None = None
    """Scene centre in the map frame, if known at start (else set by ``robotd ctl center``)."""
    goals: list[tuple[float, float]] = Field(default_factory=list)
    """(d metres, θ degrees) goals to visit in order once the centre is known."""
    circle_steps: int = Field(0, ge=0)
    """If > 0 and no goals are given, one full circle in this many steps."""
    circumvent_offset: float = Field(0.55, gt=0.0)
    """Radius change of a detour around an obstacle, metres: wider than two robots pass
    side by side without the lidar guard's flank check objecting (flank_range plus a
    robot radius plus the margin, 0.53 m), so a detour can pass a parked robot."""
    circumvent_pass: float = Field(1.2, gt=0.0)
    """How far a detour goes round before coming back, metres of the goal's circle: from
    where the lidar guard stopped it (0.5 m short) past an object of 0.5 m and the robot."""
    control_socket: str = "robotd.sock"
    """Unix socket for ``robotd ctl``, relative to state_dir unless absolute."""


class PeerAddress(Section):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    host: str
    port: int = Field(gt=0, lt=65536)


class OperatorAccess(Section):
    """An operator this robot takes commands from (``robotd station``) and its own key."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    key_file: Path
    """The operator's key (at least 16 bytes; not the fleet key), relative to state_dir
    unless absolute: whoever holds it can steer this robot."""


class OperatorLinkConfig(Section):
    """The robot's end of the operator link (robotd/net/operator.py)."""

    listen_host: str = "0.0.0.0"
    listen_port: int = Field(47200, gt=0, lt=65536)
    status_period_s: float = Field(0.2, gt=0.0)
    """How often a report (state, place on the circle, SLAM, merge, links, faults) goes out."""
    scan_period_s: float = Field(0.2, gt=0.0)
    """How often a scan goes to a station that asked for scans (the latest one only)."""
    max_clients: int = Field(4, gt=0)
    """Operator connections at once, authenticated or not."""
    handshake_timeout_s: float = Field(2.0, gt=0.0)
    write_timeout_s: float = Field(2.0, gt=0.0)
    """A station that does not take our bytes within this time is dropped (it redials)."""
    teleop_max_v: float = Field(0.3, gt=0.0)
    """Teleop speeds are clamped to these (and to the base's limits)."""
    teleop_max_omega: float = Field(1.0, gt=0.0)


class ZenohConfig(Section):
    """The Zenoh transport (``net.transport: zenoh``, robotd/net/zenoh.py, docs/fleet.md)."""

    mode: Literal["peer", "client"] = "peer"
    """``peer``: robots on one LAN find each other (multicast scouting) and talk directly;
    ``client``: each robot talks through the routers in ``connect`` (fleets across subnets)."""
    allow: list[str] = Field(default_factory=list)
    """Names (shell patterns, e.g. ``tb-*``) of the robots whose data we take: a robot that
    joins under a matching name needs no change on the others. Empty: no peers."""
    connect: list[str] = Field(default_factory=list)
    """Zenoh endpoints to dial (``tcp/10.0.0.1:7447``): the routers in client mode, or
    peers beyond multicast's reach in peer mode."""
    listen: list[str] = Field(default_factory=list)
    """Endpoints to listen on (peer mode; empty: Zenoh's default)."""
    scouting: bool = True
    """Multicast scouting in peer mode (off: only ``connect`` and gossip find peers)."""
    prefix: str = Field("robotd", pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")
    """Key expression prefix: fleets sharing a network keep to their own prefix."""

    @model_validator(mode="after")
    def _client_needs_a_router(self) -> ZenohConfig:
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one router in connect")
        return self


class NetConfig(Section):
    """Peer exchange (§3.2.3): over TCP, one authenticated link per ordered pair of robots;
    over Zenoh, pub/sub (``zenoh``); the operator link (``operators``, ``operator``)."""

    transport: Literal["tcp", "zenoh"] = "tcp"
    """``tcp``: the configured ``peers`` by address; ``zenoh``: the names in ``zenoh.allow``,
    found on the LAN or through routers (docs/fleet.md)."""
    zenoh: ZenohConfig = ZenohConfig()
    listen_host: str = "0.0.0.0"
    listen_port: int = Field(47100, gt=0, lt=65536)
    peers: list[PeerAddress] = Field(default_factory=list)
    key_file: Path | None = None
    """Fleet key for HMAC-SHA256 (at least 16 bytes); kept out of the YAML itself, in a
    file only its owner may read. Relative to state_dir unless absolute. Required as soon
    as ``peers`` is not empty, unless systemd hands the key over (``key_credential``)."""
    key_credential: str = Field("fleet.key", min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    """Name of the systemd credential holding the fleet key (``LoadCredential=NAME:PATH``);
    when ``$CREDENTIALS_DIRECTORY`` holds it, it is used instead of ``key_file``."""
    period_s: float = Field(2.0, gt=0.0)
    """How often the map goes to each peer at most (only when it changed)."""
    pose_period_s: float = Field(0.2, gt=0.0)
    """How often our state (centre, pose, depart point) goes to each peer, with our merge
    result when there is a new one: the controller's pace, so that peers' positions in the
    common frame are current (issue 18; the report used tf for this)."""
    max_frame_bytes: int = Field(4 * 1024 * 1024, gt=1024)
    """Largest frame accepted or sent; checked on the length prefix, before buffering."""
    max_entries: int = Field(64, gt=0)
    """Largest array or map inside a message (merge rotations, scores...)."""
    zlib_level: int = Field(6, ge=0, le=9)
    reconnect_min_s: float = Field(0.5, gt=0.0)
    reconnect_max_s: float = Field(10.0, gt=0.0)
    connect_timeout_s: float = Field(5.0, gt=0.0)
    handshake_timeout_s: float = Field(1.0, gt=0.0)
    """Time a new connection has to complete the challenge/hello exchange (a peer answers
    the challenge within a round trip; a client that does not is dropped)."""
    frame_timeout_s: float = Field(10.0, gt=0.0)
    """Once a frame's first byte arrived, the whole frame must follow within this time
    (slow-loris guard)."""
    silence_timeout_s: float = Field(10.0, gt=0.0)
    """An inbound link with no frame for this long is closed (the peer redials)."""
    write_timeout_s: float = Field(5.0, gt=0.0)
    """A peer that does not take our bytes within this time is dropped and redialled."""
    max_pending: int = Field(256, gt=0)
    """Inbound connections that have not authenticated yet, from all sources together
    (each costs a socket and a few kB while it has ``handshake_timeout_s``). Authenticated
    links do not count: there is one per configured peer."""
    max_pending_per_source: int = Field(128, gt=0)
    """...and from one source address. Strangers on a peer's own address (the sim's
    loopback fleet) cannot be told from it before its hello: slots enough for them all
    are what keeps it from being starved. A source at its limit replaces its oldest
    pending connection by its newest; when all are taken, a newcomer takes the oldest one
    of the source holding the most (see robotd/net/admission.py)."""
    listen_backlog: int = Field(1024, gt=0)
    """The kernel's queue of connections not accepted yet: a flood must not fill it before
    a peer's connection is looked at."""
    operators: list[OperatorAccess] = Field(default_factory=list)
    """Operators (stations) this robot accepts commands from; none: no operator link."""
    operator: OperatorLinkConfig = OperatorLinkConfig()

    @model_validator(mode="after")
    def _backoff_order(self) -> NetConfig:
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be at least reconnect_min_s")
        names = [o.name for o in self.operators]
        if len(set(names)) != len(names):
            raise ValueError("operators lists an operator twice")
        return self


class MergeConfig(Section):
    profile: Literal["robotd", "report"] = "robotd"
    """``report``: the report's method as printed (§3.3.1, eq. 3.10-3.12), to see what each
    addition buys: no translation search, no symmetry vote, no polish, every occupied cell
    in the coarse search, the best accepted order taken without a margin, and every accept
    taken as the merge in use (``confirmations`` and ``flip_switch`` ignored)."""
    method: Literal["similarity", "hough"] = "similarity"
    roi_size: float = Field(5.7, gt=0.0)
    """Side of the square region of interest about the centre, metres (§3.3)."""
    nu_min: float = Field(0.40, ge=0.0, le=1.0)
    """Whole-map ω̃ every pair must reach (eq. 3.12)."""
    n_min: int = Field(100, ge=0)
    """Whole-map agr + dis cells every pair must have."""
    flip_min: int = Field(8, ge=0)
    """Symmetry-breaking votes (cells) by which a hypothesis must beat every symmetric
    rival: each map turned by 180°, or by any angle of a symmetry the maps show."""
    pair_dissent: int = Field(2, ge=1)
    """Votes against its own relative angle that make any one pair refuse a hypothesis."""
    sum_margin: float = Field(0.05, ge=0.0)
    """Σν by which the best hypothesis must beat a distinct accepted rival."""
    vote_cells: int = Field(2, ge=0)
    """Tolerance of a symmetry-breaking vote, cells."""
    mirror_cells: int = Field(3, ge=0)
    """Tolerance of the symmetry test that finds symmetry-breaking cells, cells."""
    precision_margin: float = Field(0.0, ge=0.0, le=1.0)
    """ω̃ by which two maps must fit better at their merge's angle than 2-3° away: they have
    no cycle to check each other (eq. 3.10), so a flat fit could be 2° off."""
    symmetry_min: float = Field(0.65, ge=0.0, le=1.0)
    """Fraction of a map's occupied cells that a rotation by 360°/n must leave on occupied
    cells for the scene to count as n-fold symmetric (180° is always checked)."""
    coarse_step_deg: float = Field(1.0, gt=0.0)
    fine_step_deg: float = Field(0.1, gt=0.0)
    fine_span_deg: float = Field(1.0, gt=0.0)
    translation_search: float = Field(0.10, ge=0.0)
    """Half-width of the translation search about the centre, metres (0 = off)."""
    translation_step: float = Field(0.05, gt=0.0)
    confirmations: int = Field(2, ge=1)
    """Accepts in a row that a change of the merge in use needs: its first rotations, a new
    peer, or a rotation contradicting it."""
    flip_switch: int = Field(12, ge=0)
    """Symmetry-breaking votes a change turning a merged peer by 180° must win by."""
    share: bool = True
    """Use the peers' merges (issue 18): verify a peer's merge in use on our maps and adopt
    it, and follow the first robot by name whose merge covers ours instead of searching.
    False: every robot searches alone (what bench/fleet.py compares against)."""


class RecordConfig(Section):
    """MCAP recording (the ``record`` plugin): files rotated by size, the oldest removed to
    stay under a total cap, chunks written out on a period so that a crash loses little."""

    directory: Path = Path("recordings")
    """Relative to state_dir unless absolute. The recorder's own: files named as it names
    them (``ROBOT-YYYYmmddTHHMMSSZ-NNN.mcap``) are removed, oldest first, to keep the cap."""
    max_file_mb: float = Field(256.0, gt=0.0, allow_inf_nan=False)
    """A file is closed and the next one opened before it grows past this size."""
    max_total_mb: float = Field(8192.0, gt=0.0, allow_inf_nan=False)
    """All recordings in ``directory`` together: before a file is opened, the oldest are
    removed until the others and a full new file fit."""
    flush_s: float = Field(0.5, gt=0.0, le=10.0, allow_inf_nan=False)
    """The open chunk goes to disk at least this often: about what a SIGKILL loses of the
    newest data (a power cut also loses what the kernel had not written out yet)."""
    topics: list[str] = Field(
        default_factory=lambda: [
            "scan",
            "odom",
            "pose",
            "slam_status",
            "map",
            "frames",
            "center",
            "peer_state",
            "merge",
            "nav_status",
            "mission",
            "safety",
        ]
    )
    """Bus topics to record (names of robotd.messages' topics); log lines always are."""
    queue_size: int = Field(4096, ge=16)
    """Messages waiting for the writer thread; beyond this the oldest are dropped."""

    @model_validator(mode="after")
    def _room_for_two_files(self) -> RecordConfig:
        if self.max_total_mb < 2 * self.max_file_mb:
            raise ValueError(
                f"max_total_mb ({self.max_total_mb:g}) must hold at least two files of "
                f"max_file_mb ({self.max_file_mb:g}): the one being written and the last one"
            )
        return self


class LiveConfig(Section):
    """The Foxglove WebSocket server (the ``live`` plugin, not in the default pipeline)."""

    host: str = "127.0.0.1"
    """Loopback by default: anyone who reaches the port sees the robot's data."""
    port: int = Field(8765, gt=0, lt=65536)
    topics: list[str] = Field(
        default_factory=lambda: [
            "scan",
            "odom",
            "pose",
            "map",
            "frames",
            "center",
            "peer_state",
            "merge",
            "nav_status",
            "mission",
            "safety",
        ]
    )
    queue_size: int = Field(256, ge=16)
    """Messages waiting for the server thread; beyond this the oldest are dropped."""


class LimitsConfig(Section):
    """What is physically possible (robotd/limits.py): every number that enters the robot,
    from the control socket, a peer, this file or the environment, is checked against these."""

    max_coord_m: float = Field(100.0, gt=0.0)
    """No position (a centre, a pose, a map's corner) lies farther than this from its frame's
    origin on either axis: a robot circling a scene stays near where its map started."""
    center_margin_m: float = Field(2.0, ge=0.0)
    """A scene centre may lie this far outside the map of the robot that set it; a goal's
    circle and a peer's pose reach this far beyond it."""
    min_resolution_m: float = Field(0.02, gt=0.0)
    """Finest map resolution accepted (ours and the peers')."""
    max_resolution_m: float = Field(0.5, gt=0.0)
    """Coarsest map resolution accepted."""
    max_map_cells: int = Field(2000 * 2000, gt=0)
    """Largest grid (width × height) accepted; a peer's is checked before decompressing."""
    merge_reach_m: float = Field(20.0, gt=0.0)
    """The merge sees each map within this of its centre (a square of this half side), so
    that its rasters, memory and time are bounded whatever a peer sends (at most
    ``limits.merge_raster_cells`` cells per map)."""
    max_goal_d_m: float = Field(25.0, gt=0.0)
    """Largest circle radius a goal may ask for (it must also reach into the map)."""


class LogConfig(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "console", "json"] = "auto"


DEFAULT_PIPELINE = [
    "kobuki",
    "rplidar",
    "slam",
    "safety",
    "center",
    "nav",
    "planner",
    "ctl",
    "peers",
    "operator",
    "merge",
]


class RobotConfig(Section):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    state_dir: Path = Path("/var/lib/robotd")
    pipeline: list[str] = Field(default_factory=lambda: list(DEFAULT_PIPELINE))
    critical: list[str] = Field(default_factory=lambda: ["safety", "kobuki"])
    """Plugins whose failure stops the base and the daemon (systemd restarts it)."""
    devices: DevicesConfig = DevicesConfig()
    slam: SlamConfig = SlamConfig()
    nav: NavConfig = NavConfig()
    net: NetConfig = NetConfig()
    merge: MergeConfig = MergeConfig()
    record: RecordConfig = RecordConfig()
    live: LiveConfig = LiveConfig()
    log: LogConfig = LogConfig()
    limits: LimitsConfig = LimitsConfig()
    plugins: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Config sections of third-party plugins, validated by each plugin's own model."""

    @field_validator("pipeline")
    @classmethod
    def _unique(cls, names: list[str]) -> list[str]:
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"plugins listed twice: {', '.join(dupes)}")
        return names

    @model_validator(mode="after")
    def _peers_are_others(self) -> RobotConfig:
        names = [p.name for p in self.net.peers]
        if self.name in names:
            raise ValueError(f"net.peers lists the robot itself ({self.name})")
        if len(set(names)) != len(names):
            raise ValueError("net.peers lists a peer twice")
        return self

    def resolve(self, path: Path) -> Path:
        """A path of the config taken relative to ``state_dir``."""
        return path if path.is_absolute() else self.state_dir / path


class ConfigError(Exception):
    """A config that cannot be used; ``lines`` are ``FILE: dotted.path: message``."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = lines


def _set_path(tree: dict[str, Any], path: list[str], value: Any) -> None:
    node = tree
    for key in path[:-1]:
        child = node.get(key)
        if not isinstance(child, dict):
            child = {}
            node[key] = child
        node = child
    node[path[-1]] = value


def env_overrides(environ: Mapping[str, str]) -> list[tuple[list[str], Any]]:
    """``ROBOTD_A__B=v`` becomes (['a', 'b'], yaml(v)). ``ROBOTD_CONFIG`` is not a field."""
    out = []
    for key, raw in sorted(environ.items()):
        if not key.startswith("ROBOTD_") or key == "ROBOTD_CONFIG":
            continue
        path = [p.lower() for p in key[len("ROBOTD_") :].split("__") if p]
        if not path:
            continue
        try:
            value = yaml.safe_load(raw)
        except (yaml.YAMLError, RecursionError):
            value = raw
        out.append((path, value))
    return out


def _format_loc(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + item)
    return "".join(parts) or "(top level)"


def parse_config(
    data: Any, source: str = "<config>", environ: Mapping[str, str] | None = None
) -> RobotConfig:
    """Validate a parsed YAML document (plus environment overrides) into a RobotConfig."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: (top level): expected a mapping, got {type(data).__name__}"])
    for path, value in env_overrides(os.environ if environ is None else environ):
        _set_path(data, path, value)
    try:
        robot = RobotConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(validation_lines(exc, source)) from None
    problems = config_problems(robot)
    if problems:
        raise ConfigError([f"{source}: {path}: {msg}" for path, msg in problems])
    return robot


def validation_lines(exc: ValidationError, source: str) -> list[str]:
    """A pydantic error as ``FILE: dotted.path: message`` lines."""
    lines = []
    for err in exc.errors():
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        lines.append(f"{source}: {_format_loc(tuple(err['loc']))}: {msg}")
    return lines


def ensure_state_dir(robot: RobotConfig) -> None:
    """Create ``state_dir`` if needed and check that this user may write there: a state_dir
    that is a file or read-only is a config error (exit 78), not a pipeline of plugins
    crash-looping on every write."""
    path = robot.state_dir
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError([f"state_dir: {path} exists and is not a directory"]) from None
    except OSError as exc:
        raise ConfigError([f"state_dir: cannot create {path}: {exc.strerror or exc}"]) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError([f"state_dir: {path} is not writable by this user"])


def load_config(path: str | Path, environ: Mapping[str, str] | None = None) -> RobotConfig:
    """Read and validate a YAML config; every problem is reported as a ConfigError line."""
    path = Path(path)
    return parse_config(read_yaml(path), str(path), environ)


def read_yaml(path: Path) -> Any:
    """A YAML file's document; every problem (missing, unreadable, bad syntax) is a
    ConfigError line naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{path}: file not found"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{path}: is a directory, not a config file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: cannot read: {exc}"]) from None
    try:
        data = yaml.safe_load(text)
    except RecursionError:
        raise ConfigError([f"{path}: YAML nested too deeply"]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise ConfigError([f"{path}: {where}: YAML syntax error: {exc.problem}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"{path}: YAML error: {exc}"]) from None
    return data
