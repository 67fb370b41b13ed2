"""The fleet as the station sees it: one frame tree for every robot, the common frame, and
each robot's row of the status table. Pure functions of the robots' reports.

Frames (Fig. 3.10, each robot's under its name): ``lyon/map`` -> ``lyon/base_link`` (SLAM's
pose); once the centre is set, ``lyon/center`` -> ``lyon/map`` and ``lyon/center`` ->
``lyon/depart``. The centre is the parent so that the common frame can be hung above it:
``fleet`` is the centre frame of a reference robot, the first of the station's list with a
merge in use (else the first with a centre), and every robot its merges in use connect to
hangs under it, rotated by its merge angle (§3.3: the merge rotates about the shared
centre; ``p_ours = R(angle) p_peer``). A robot not merged yet stays a tree of its own,
shown in its own ``<robot>/map``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from robotd.frames import (
    BASE_LINK,
    CENTER,
    DEPART,
    MAP,
    FrameError,
    FrameTree,
    Pose2D,
    circle_coordinates,
)
from robotd.net.wire.operator_bodies import Report

FLEET_FRAME = "fleet"


def frame_of(robot: str, frame: str) -> str:
    """A robot's frame as the station names it: ``lyon/map``."""
    return f"{robot}/{frame}"


def common_rotations(
    order: Sequence[str], merges: Mapping[str, Mapping[str, float] | None]
) -> tuple[str | None, dict[str, float]]:
    """The reference robot and the rotation of each robot's centre frame into the common
    frame, for the robots the merges in use connect to it.

    ``merges[a][p]`` is a's merge in use for p: p's centre frame turned by it is a's. The
    reference is the first robot of ``order`` with a merge in use; None (and no rotations)
    while nobody has merged.
    """
    ref = next((name for name in order if merges.get(name)), None)
    if ref is None:
        return None, {}
    edges: dict[str, dict[str, float]] = {}
    for a, current in merges.items():
        for p, angle in (current or {}).items():
            edges.setdefault(a, {}).setdefault(p, angle)
            edges.setdefault(p, {}).setdefault(a, -angle)
    rotations = {ref: 0.0}
    frontier = [ref]
    while frontier:
        a = frontier.pop(0)
        for p, angle in sorted(edges.get(a, {}).items()):
            if p not in rotations:
                rotations[p] = math.atan2(
                    math.sin(rotations[a] + angle), math.cos(rotations[a] + angle)
                )
                frontier.append(p)
    return ref, {name: rotations[name] for name in order if name in rotations}


def fleet_tree(order: Sequence[str], reports: Mapping[str, Report]) -> FrameTree:
    """Every robot's frames under its name, and the common frame (see the module doc)."""
    tree = FrameTree(root=FLEET_FRAME)
    for name in order:
        r = reports.get(name)
        if r is None:
            continue
        if r.pose is not None:
            tree = tree.with_edge(frame_of(name, MAP), frame_of(name, BASE_LINK), r.pose)
        if r.center is not None:
            cx, cy = r.center
            tree = tree.with_edge(
                frame_of(name, CENTER), frame_of(name, MAP), Pose2D(-cx, -cy, 0.0)
            )
            if r.depart is not None:
                tree = tree.with_edge(frame_of(name, CENTER), frame_of(name, DEPART), r.depart)
    centred = [n for n in order if n in reports and reports[n].center is not None]
    ref, rotations = common_rotations(centred, {n: reports[n].merge_current for n in centred})
    if ref is None and centred:
        rotations = {centred[0]: 0.0}
    for name, angle in rotations.items():
        if name in centred:
            tree = tree.with_edge(FLEET_FRAME, frame_of(name, CENTER), Pose2D(0.0, 0.0, angle))
    return tree


def point_in(
    tree: FrameTree, target: str, frame_id: str, x: float, y: float
) -> tuple[float, float]:
    """(x, y) given in ``frame_id`` expressed in ``target`` (FrameError if they are not
    connected: a robot not merged yet cannot take a point clicked in the fleet frame)."""
    source = frame_id or target
    if source == target:
        return x, y
    p = tree.lookup(target, source).apply((x, y))
    return float(p[0]), float(p[1])


def goal_at(report: Report, x: float, y: float) -> tuple[float, float]:
    """(d, θ) of a point of the robot's centre frame (eqs. 3.1-3.2): its goal there."""
    if report.depart is None:
        raise FrameError("no depart point yet (the centre was not set)")
    return circle_coordinates(Pose2D(x, y, 0.0), report.depart)


def status_row(
    name: str, report: Report | None, age: float | None, link: str, stale_s: float
) -> dict[str, Any]:
    """One robot's row of ``robotd station status`` and ``/fleet/status``."""
    if report is None:
        return {"robot": name, "link": link, "state": "-", "faults": ""}
    merged = report.merge_current or {}
    link_text = link if link != "up" or age is None or age <= stale_s else f"stale {age:.1f} s"
    mission = report.mission
    return {
        "robot": name,
        "link": link_text,
        "age_s": None if age is None else round(age, 2),
        "state": report.nav_state + (" (teleop)" if report.teleop else ""),
        "theta_deg": None if report.theta is None else round(math.degrees(report.theta), 1),
        "d_m": None if report.d is None else round(report.d, 3),
        "slam_updates": report.slam_updates,
        "merge": ", ".join(f"{p} {math.degrees(a):+.1f}°" for p, a in sorted(merged.items()))
        or f"none ({report.merges_tried} tried)",
        "mission": "-"
        if mission is None
        else f"{mission.reached}/{mission.total}" + (" done" if mission.completed else ""),
        "peers": {
            p: None if link.age_s is None else round(link.age_s, 1)
            for p, link in sorted(report.peers.items())
        },
        "faults": "; ".join(report.faults),
    }


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The status rows as a fixed-width table for a terminal."""
    columns = [
        ("robot", "robot"),
        ("link", "link"),
        ("state", "state"),
        ("theta_deg", "θ°"),
        ("d_m", "d m"),
        ("slam_updates", "SLAM"),
        ("merge", "merge in use"),
        ("mission", "goals"),
        ("faults", "faults"),
    ]

    def cell(row: Mapping[str, Any], key: str) -> str:
        value = row.get(key)
        if value is None or value == "":
            return "-"
        if isinstance(value, float):
            return f"{value:.1f}" if key == "theta_deg" else f"{value:.2f}"
        return str(value)

    cells = [[title for _, title in columns]] + [[cell(r, k) for k, _ in columns] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(columns))]
    return "\n".join(
        "  ".join(text.ljust(w) for text, w in zip(line, widths, strict=True)).rstrip()
        for line in cells
    )
