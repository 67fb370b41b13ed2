"""A simulated run's faults scored against the world's ground truth: the pure half of
:mod:`robotd.sim.faults` (which injects them), kept apart so that scoring a finished run
folder reads files and numpy only, never the asyncio machinery that ran the faults.

:func:`faults_section` scores each fault from truth.jsonl, the event log and the robots'
recordings: the time until the base was still, the distance and rotation travelled
meanwhile, collisions, the time until the robot was back on its circle with a merge in use,
and the SLAM error before and after.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from robotd.arrays import FloatArray
from robotd.messages import MergeResult, PoseStamped
from robotd.sim.truth import MERGE_TOL_DEG, Truth, merge_errors_deg, slam_errors

STILL_SPEED_M_S = 0.01
STILL_TURN_DEG_S = 1.0
STILL_HOLD_S = 0.3
"""Still: below both speeds for this long (one slow truth sample is not a stop)."""
MOVING_SPEED_M_S = 0.05
MOVING_HOLD_S = 1.0
"""Driving again: at least this speed for this long."""
ON_CIRCLE_M = 0.10
"""On its circle: within this of the distance from the scene centre it drove at before
the fault (the circle it started on, if it was not moving)."""
CIRCLE_WINDOW_S = 5.0
SLAM_WINDOW_S = 10.0
"""SLAM error is averaged over this long before a fault and after the robot is back."""


@dataclass(frozen=True)
class Motion:
    """One robot's true motion: per interval between truth samples k and k+1, its speed
    and turn rate; per sample, its distance from the scene centre."""

    t: FloatArray
    xy: FloatArray
    theta: FloatArray
    speed: FloatArray
    turn_deg_s: FloatArray
    d: FloatArray

    @classmethod
    def from_truth(cls, truth: Truth, i: int, center: tuple[float, float]) -> Motion:
        t = truth.times
        xy = truth.poses[:, i, :2]
        theta = np.unwrap(truth.poses[:, i, 2])
        dt = np.maximum(np.diff(t), 1e-9)
        speed = np.hypot(*np.diff(xy, axis=0).T) / dt
        turn = np.degrees(np.abs(np.diff(theta))) / dt
        d = np.hypot(xy[:, 0] - center[0], xy[:, 1] - center[1])
        return cls(t, xy, theta, speed, turn, d)

    def still(self) -> npt.NDArray[np.bool_]:
        return (self.speed < STILL_SPEED_M_S) & (self.turn_deg_s < STILL_TURN_DEG_S)

    def first_held(
        self, flags: npt.NDArray[np.bool_], since: float, until: float, hold: float
    ) -> int | None:
        """The first sample k with ``since <= t[k] < until`` from which ``flags`` (per
        interval) hold for ``hold`` seconds."""
        start: int | None = None
        for k in range(int(np.searchsorted(self.t, since)), len(flags)):
            if self.t[k] >= until and start is None:
                return None
            if not flags[k]:
                start = None
                continue
            if start is None:
                start = k
            if self.t[k + 1] - self.t[start] >= hold:
                return start
        return None

    def travel(self, lo: float, hi: float) -> tuple[float, float]:
        """Distance (m) and rotation (°) travelled between two times."""
        a, b = np.searchsorted(self.t, [lo, hi])
        b = max(a, min(b, len(self.t) - 1))
        steps = np.hypot(*np.diff(self.xy[a : b + 1], axis=0).T)
        turns = np.abs(np.diff(self.theta[a : b + 1]))
        return float(steps.sum()), float(np.degrees(turns.sum()))

    def circle_before(self, t: float, default: float) -> float:
        """The radius the robot was driving on in the seconds before ``t`` (the median of
        its distance from the centre while it moved), else ``default``."""
        a, b = np.searchsorted(self.t, [t - CIRCLE_WINDOW_S, t])
        moving = self.speed[a:b] >= MOVING_SPEED_M_S
        return float(np.median(self.d[a:b][moving])) if moving.any() else default

    def moving_before(self, t: float) -> bool:
        a, b = np.searchsorted(self.t, [t - 2.0, t])
        return bool(b > a and np.any(self.speed[a:b] >= MOVING_SPEED_M_S))


def merge_timeline(
    merges: Sequence[MergeResult], deaths: Sequence[float]
) -> list[tuple[float, dict[str, float] | None]]:
    """The merge in use over time: each result's ``current``, and none from each death of
    the daemon until its next result (a dead robot uses nothing)."""
    steps = [(m.stamp, m.current) for m in merges] + [(t, None) for t in deaths]
    return sorted(steps, key=lambda s: s[0])


def in_use_at(
    timeline: Sequence[tuple[float, dict[str, float] | None]], t: float
) -> dict[str, float] | None:
    current = None
    for stamp, value in timeline:
        if stamp > t:
            break
        current = value
    return current


@dataclass
class RobotEvidence:
    """What the scoring of one robot's faults reads."""

    index: int
    motion: Motion
    radius: float
    timeline: list[tuple[float, dict[str, float] | None]]
    poses: list[PoseStamped]
    events: list[dict[str, Any]]


def score_fault(
    start: dict[str, Any],
    end: dict[str, Any] | None,
    until: float,
    robot: RobotEvidence,
    truth: Truth,
    names: Sequence[str],
    since: float,
) -> dict[str, Any]:
    """One fault's row (module docstring); ``until`` bounds the search (the robot's next
    fault, or the end of the truth), ``since`` is the mission's start."""
    m = robot.motion
    t0 = float(start["t"])
    t_end = float(end["t"]) if end is not None else t0
    k_still = m.first_held(m.still(), t0, until, STILL_HOLD_S)
    t_still = None if k_still is None else max(t0, float(m.t[k_still]))
    travelled, rotated = m.travel(t0, t_still if t_still is not None else max(t_end, t0))
    on_circle = np.abs(m.d - m.circle_before(t0, robot.radius)) <= ON_CIRCLE_M
    want_motion = m.moving_before(t0)
    back_flags = on_circle[:-1] & (m.speed >= MOVING_SPEED_M_S if want_motion else True)
    # Back comes after the fault, and after the stop it caused if it caused one (a killed
    # robot's base drives on for a moment, on its circle, with its merge in the timeline).
    search_from = max(t_end, t_still if t_still is not None else t_end)
    hold = MOVING_HOLD_S if want_motion else 0.0
    k_moving = m.first_held(back_flags, search_from, until, hold)
    t_moving = None if k_moving is None else max(search_from, float(m.t[k_moving]))
    t_back = None
    search = search_from
    while search < until:
        k = m.first_held(back_flags, search, until, hold)
        if k is None:
            break
        if in_use_at(robot.timeline, float(m.t[k])) is not None:
            t_back = max(search_from, float(m.t[k]))
            break
        search = float(m.t[k + 1])
    current = None if t_back is None else in_use_at(robot.timeline, t_back)
    errors = merge_errors_deg(truth, robot.index, names, current or {})
    window = [e for e in robot.events if t0 <= e["t"] <= (t_back or until)]
    hits = [
        c
        for c in truth.collisions
        if c.get("robot") == names[robot.index]
        and t0 <= float(c["t"]) <= (t_back if t_back is not None else until)  # type: ignore[arg-type]
    ]

    def after(event: str) -> float | None:
        found = next((e["t"] for e in window if e["event"] == event), None)
        return None if found is None else float(found) - t0

    def slam(lo: float, hi: float) -> float | None:
        err = slam_errors(truth, robot.index, [p for p in robot.poses if lo <= p.stamp <= hi])
        value = err.get("trans_mean_m")
        return None if value is None else float(value)

    after_from = t_back if t_back is not None else t_end
    return {
        "robot": names[robot.index],
        "kind": start["kind"],
        "at_s": t0 - since,
        "duration_s": start.get("duration"),
        "skipped": start["event"] == "fault_skipped",
        "still_after_s": None if t_still is None else t_still - t0,
        "travelled_m": travelled,
        "rotated_deg": rotated,
        "collisions": len(hits),
        "died_after_s": after("died"),
        "watchdog_after_s": after("watchdog_timeout"),
        "base_stop_after_s": after("base_stop"),
        "restarts": sum(1 for e in window if e["event"] == "started"),
        "driving_after_s": None if t_moving is None else t_moving - t0,
        "back_after_s": None if t_back is None else t_back - t0,
        "merge_in_use": sorted(current or {}),
        "merge_correct": None
        if current is None
        else all(e <= MERGE_TOL_DEG for e in errors.values()),
        "slam_before_m": slam(t0 - SLAM_WINDOW_S, t0),
        "slam_after_m": slam(after_from, after_from + SLAM_WINDOW_S),
    }


def faults_section(
    events: Sequence[dict[str, Any]],
    truth: Truth,
    names: Sequence[str],
    merges: Mapping[str, Sequence[MergeResult]],
    poses: Mapping[str, Sequence[PoseStamped]],
    center: tuple[float, float],
    since: float,
) -> dict[str, Any]:
    """report.json's ``supervision`` section: every fault scored (:func:`score_fault`), and
    per robot what the simulator's systemd did."""
    by_robot: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for e in events:
        by_robot.setdefault(e["robot"], []).append(e)
    end_of_truth = float(truth.times[-1]) if len(truth.times) else since
    rows: list[dict[str, Any]] = []
    robots: dict[str, Any] = {}
    for i, name in enumerate(names):
        own = by_robot.get(name, [])
        deaths = [float(e["t"]) for e in own if e["event"] == "died"]
        start = truth.start(i)
        evidence = RobotEvidence(
            i,
            Motion.from_truth(truth, i, center),
            math.hypot(start.x - center[0], start.y - center[1]),
            merge_timeline(merges.get(name, []), deaths),
            list(poses.get(name, [])),
            own,
        )
        starts = [e for e in own if e["event"] in ("fault", "fault_skipped")]
        for n, fault in enumerate(starts):
            end = next(
                (e for e in own if e["event"] == "fault_end" and e["index"] == fault["index"]),
                None,
            )
            until = float(starts[n + 1]["t"]) if n + 1 < len(starts) else end_of_truth
            rows.append(score_fault(fault, end, until, evidence, truth, names, since))
        stops = [e for e in own if e["event"] == "base_stop"]
        mission = next((e for e in reversed(own) if e["event"] == "mission"), None)
        robots[name] = {
            "starts": sum(1 for e in own if e["event"] == "started"),
            "watchdog_timeouts": sum(1 for e in own if e["event"] == "watchdog_timeout"),
            "deaths": [e["how"] for e in own if e["event"] == "died"],
            "base_stops_failed": sum(1 for e in stops if e["returncode"] != 0),
            "base_stop_max_s": max((float(e["took_s"]) for e in stops), default=None),
            "not_restarted": next((e["why"] for e in own if e["event"] == "not_restarted"), None),
            "mission": None if mission is None else mission.get("mission"),
        }
    rows.sort(key=lambda r: r["at_s"])
    leftovers = next((e for e in events if e["event"] == "leftover_processes"), None)
    return {
        "faults": rows,
        "robots": robots,
        "leftover_processes": None if leftovers is None else leftovers["pids"],
        "outcome": next((e["outcome"] for e in events if e["event"] == "outcome"), None),
    }


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "–"
    return format(value, spec) if isinstance(value, float) else str(value)


def render_faults(section: Mapping[str, Any]) -> str:
    """report.md's part for :func:`faults_section`."""
    lines = [
        "",
        "## Supervision and faults",
        "",
        "The simulator runs each daemon as deploy/robotd.service would (watchdog, restart, "
        "`robotd base stop` after every death). Times are from the fault's start. Still: "
        f"below {STILL_SPEED_M_S} m/s and {STILL_TURN_DEG_S} °/s for {STILL_HOLD_S} s. On "
        f"its circle again: after the fault (and the stop it caused), within {ON_CIRCLE_M} m "
        f"of the circle it drove on before and driving again for {MOVING_HOLD_S} s; then also "
        f"with a merge in use. SLAM error: mean over {SLAM_WINDOW_S:.0f} s before the fault "
        "and after it was back.",
        "",
        "| robot | starts | watchdog timeouts | deaths | base stops failed | "
        "slowest base stop s | mission |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in section["robots"].items():
        mission = r.get("mission") or {}
        if r.get("not_restarted"):
            outcome = f"not restarted: {r['not_restarted']}"
        elif mission.get("completed"):
            outcome = "completed"
        elif mission.get("gave_up"):
            outcome = f"gave up: {mission['gave_up']}"
        else:
            outcome = "not completed" if mission else "–"
        lines.append(
            f"| {name} | {r['starts']} | {r['watchdog_timeouts']} | "
            f"{', '.join(r['deaths']) or '–'} | {r['base_stops_failed']} | "
            f"{_fmt(r['base_stop_max_s'], '.2f')} | {outcome} |"
        )
    left = section.get("leftover_processes")
    lines += [
        "",
        "Processes of the run left behind at its end: "
        + ("not checked" if left is None else str(len(left)))
        + ".",
        "",
    ]
    if not section["faults"]:
        return "\n".join(lines)
    lines += [
        "| robot | fault | at s | for s | still after s | travelled m | rotated ° | collisions "
        "| restarts | on its circle again after s | and with a merge in use after s "
        "| merge in use then | SLAM error before → after m |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in section["faults"]:
        merge = (
            "–"
            if f["merge_correct"] is None
            else ("correct " if f["merge_correct"] else "WRONG ") + ", ".join(f["merge_in_use"])
        )
        kind = f["kind"] + (" (skipped: daemon down)" if f["skipped"] else "")
        lines.append(
            f"| {f['robot']} | {kind} | {f['at_s']:.1f} | {_fmt(f['duration_s'], '.0f')} | "
            f"{_fmt(f['still_after_s'], '.2f')} | {f['travelled_m']:.3f} | "
            f"{f['rotated_deg']:.1f} | {f['collisions']} | {f['restarts']} | "
            f"{_fmt(f['driving_after_s'], '.1f')} | {_fmt(f['back_after_s'], '.1f')} | {merge} | "
            f"{_fmt(f['slam_before_m'], '.3f')} → {_fmt(f['slam_after_m'], '.3f')} |"
        )
    lines.append("")
    return "\n".join(lines)
