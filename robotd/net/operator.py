"""The operator link's pure part, the robot's end: what the ``operator`` plugin
(:mod:`robotd.net.operator_plugin`) reports and how it finds a station's key. A report is
a function of the bus's latest messages (:func:`robot_report`, :func:`scan_report`), kept
apart from the plugin's sockets so that it is tested, and read, on its own.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robotd.bus import Bus
from robotd.config import RobotConfig
from robotd.frames import BASE_LINK, CENTER, DEPART, MAP, FrameError
from robotd.messages import CENTER as CENTER_TOPIC
from robotd.messages import (
    FRAMES,
    MERGE,
    MISSION,
    NAV_STATUS,
    SAFETY,
    SLAM_STATUS,
    DeviceStatus,
    NavState,
    PeerState,
    Scan,
)
from robotd.messages import MAP as MAP_TOPIC
from robotd.net.config import OperatorAccess
from robotd.net.wire.base import (
    systemd_credential,
)
from robotd.net.wire.operator_bodies import (
    Mission,
    PeerLink,
    Report,
    ScanReport,
)

OPERATOR_GOAL_ID_BASE = 3 << 29
"""Goal ids of the station's goals: apart from the planner's (from 1) and ctl's (1 << 30)."""


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _lookup(frames: Any, target: str, source: str) -> Any:
    if frames is None:
        return None
    try:
        return frames.tree.lookup(target, source)
    except FrameError:
        return None


@dataclass
class RobotView:
    """What the robot's topics say now, as the reports need it (kept up to date by the
    plugin; :func:`robot_report` turns it into a report)."""

    peers: dict[str, PeerState] = field(default_factory=dict)
    devices: dict[str, DeviceStatus] = field(default_factory=dict)
    teleop_since: float | None = None
    """When the current teleop session began; None while nobody drives by hand."""


def robot_report(seq: int, bus: Bus, view: RobotView, now: float) -> Report:
    """The report of this instant from the bus's latest messages (pure but for reading)."""
    nav = bus.latest(NAV_STATUS)
    frames = bus.latest(FRAMES)
    center = bus.latest(CENTER_TOPIC)
    slam = bus.latest(SLAM_STATUS)
    grid = bus.latest(MAP_TOPIC)
    merge = bus.latest(MERGE)
    mission = bus.latest(MISSION)
    safety = bus.latest(SAFETY)
    faults: list[str] = []
    for name, dev in sorted(view.devices.items()):
        if not dev.up:
            faults.append(f"{name} down: {dev.detail}"[:200])
    if safety is not None and safety.active:
        faults.append(f"{safety.kind}: {safety.detail}"[:200])
    if nav is not None and nav.state is NavState.BLOCKED:
        faults.append(f"blocked: {nav.reason}"[:200])
    if mission is not None and mission.gave_up:
        faults.append(f"gave up: {mission.gave_up}"[:200])
    return Report(
        seq=seq,
        nav_state="unknown" if nav is None else nav.state.value,
        d=None if nav is None else _finite_or_none(nav.d),
        theta=None if nav is None else _finite_or_none(nav.theta),
        goal_id=0 if nav is None else nav.goal_id,
        reason="" if nav is None else nav.reason[:200],
        center=None if center is None else (center.x, center.y),
        pose=_lookup(frames, MAP, BASE_LINK),
        depart=_lookup(frames, CENTER, DEPART),
        slam_updates=0 if slam is None else slam.updates,
        slam_dropped=0 if slam is None else slam.dropped,
        map_version=None if grid is None else grid.version,
        merge_current=None if merge is None else merge.current,
        merges_tried=bus.stats[MERGE.name].published if MERGE.name in bus.stats else 0,
        merge_accepted=None if merge is None else merge.accepted,
        depart_owner=None if merge is None else merge.depart_owner,
        mission=None
        if mission is None
        else Mission(
            mission.goals_reached, mission.goals_total, mission.completed, mission.gave_up[:200]
        ),
        peers={
            name: PeerLink(max(0.0, now - p.received), p.connected)
            for name, p in sorted(view.peers.items())
        },
        faults=tuple(faults[:16]),
        teleop=view.teleop_since is not None,
    )


def scan_report(seq: int, scan: Scan) -> ScanReport:
    """A scan for display: millimetres as uint16, 0 where the sample is invalid."""
    mm = np.clip(np.round(scan.ranges * 1000.0), 1, 65535)
    ranges = np.where(scan.valid & np.isfinite(scan.ranges), mm, 0).astype("<u2")
    n = len(scan)
    return ScanReport(
        seq,
        float(scan.angles[0]) if n else 0.0,
        float(scan.angles[-1]) if n else 0.0,
        float(scan.range_max),
        ranges.tobytes(),
    )


OPERATOR_CREDENTIALS = "operators"
"""The unit's credential for the stations' keys, a folder (deploy/robotd.service:
``LoadCredential=operators:/etc/robotd/operators``): systemd hands each file of it over as
``operators_<file name>``."""


def operator_key_path(
    robot: RobotConfig, operator: OperatorAccess, environ: Mapping[str, str]
) -> tuple[Path, bool]:
    """Where an operator's key is and whether it must be owner-only: its systemd credential
    (:data:`OPERATOR_CREDENTIALS`, named after the key file) when ``$CREDENTIALS_DIRECTORY``
    holds it — the service's dynamic user cannot read root's file itself — else
    ``key_file``."""
    credential = systemd_credential(environ, f"{OPERATOR_CREDENTIALS}_{operator.key_file.name}")
    if credential is not None:
        return credential, False
    return robot.resolve(operator.key_file), True
