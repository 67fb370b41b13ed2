"""Score a simulated mission against the world's ground truth: report.json, report.md, PNGs.

Every number comes from the robots' own recordings (what each daemon published: poses,
merge results, maps, mission progress) compared with the truth log the world wrote; nothing
is taken from the daemons' word about themselves. SLAM error is measured in each robot's map
frame (its start pose); a merge is correct when every rotation is within ``MERGE_TOL_DEG`` of
the true one (the merge cases' criterion). A merge *in use* (``MergeResult.current``, what
the robot navigates and fuses with) is judged the same way on every cycle.

A run folder is re-scorable on its own (``robotd sim --rescore DIR``): ``truth.jsonl``
holds the scene, the seed, the robots' names and start poses; ``run.json`` what the launcher
measured live (wall time, CPU, exit codes, faults); each ``<robot>/`` its config and its
recordings. :func:`score_run` reads only those.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robotd.config import ConfigError, load_config
from robotd.messages import (
    MergeResult,
    MissionStatus,
    NavState,
    NavStatus,
    OccupancyGrid,
    PeerState,
    PoseStamped,
    SceneCenter,
)
from robotd.record.reader import RecordingError, read_messages
from robotd.sim.scene import SceneError, scene_from_json
from robotd.sim.truth import (
    MERGE_TOL_DEG,
    Truth,
    merge_errors_deg,
    rasterize,
    read_truth,
    render_truth_png,
    slam_errors,
)

if TYPE_CHECKING:
    from robotd.sim.scene import Scene
    from robotd.sim.units import RobotRun
    from robotd.sim.world import World

RUN_FILE = "run.json"
"""What the launcher measured live, beside truth.jsonl (module docstring)."""

# Table 3.1 of the report: accepted matches, false positives, % false validation, time to
# first match (s; None where the report has "n.A.").
REPORT_TABLE_3_1: dict[int, tuple[str, int, int, float, float | None]] = {
    1: ("no object", 152, 84, 55.3, 127.0),
    2: ("one chair", 314, 173, 55.1, 155.0),
    3: ("small box", 208, 4, 1.9, None),
    4: ("overturned chair", 258, 0, 0.0, None),
    5: ("chair and small box", 182, 0, 0.0, 12.0),
    6: ("chair and small box - symmetric", 388, 58, 14.9, 20.0),
    7: ("two chairs", 431, 129, 29.9, 46.0),
    8: ("two chairs and small box", 338, 3, 0.9, 31.0),
}


@dataclass
class Recording:
    """What one robot published, read back from its MCAP files."""

    poses: list[PoseStamped] = field(default_factory=list)
    merges: list[MergeResult] = field(default_factory=list)
    moving_since: float | None = None
    """When navigation first reported motion: the report's "robots starting to move"."""
    last_map: OccupancyGrid | None = None
    center: SceneCenter | None = None
    peers: dict[str, PeerState] = field(default_factory=dict)
    missions: list[MissionStatus] = field(default_factory=list)
    """The planner's mission state, as it changed."""
    error: str = ""
    recovered: list[str] = field(default_factory=list)
    """What was recovered from files the daemon did not close (killed while recording)."""


def read_recording(state_dir: Path) -> Recording:
    """What one robot published, from its MCAP files (the only reader of recordings here)."""
    rec = Recording()
    paths = sorted((state_dir / "recordings").glob("*.mcap"))
    if not paths:
        rec.error = f"no recording under {state_dir / 'recordings'}"
        return rec
    topics = {"pose", "merge", "map", "center", "peer_state", "nav_status", "mission"}
    stream = read_messages(paths, topics)
    try:
        for item in stream:
            msg = item.msg
            if isinstance(msg, MissionStatus):
                rec.missions.append(msg)
            elif isinstance(msg, NavStatus):
                if rec.moving_since is None and msg.state is NavState.MOVING:
                    rec.moving_since = msg.stamp
            elif isinstance(msg, PoseStamped):
                rec.poses.append(msg)
            elif isinstance(msg, MergeResult):
                rec.merges.append(msg)
            elif isinstance(msg, OccupancyGrid):
                rec.last_map = msg
            elif isinstance(msg, SceneCenter):
                rec.center = msg
            elif isinstance(msg, PeerState):
                old = rec.peers.get(msg.name)
                if msg.map is None and old is not None and old.map is not None:
                    continue  # keep the last state that carried a map, for the picture
                rec.peers[msg.name] = msg
    except RecordingError as exc:
        rec.error = str(exc)
    rec.recovered = stream.damage()
    return rec


def merge_stats(
    truth: Truth, i: int, names: Sequence[str], merges: Sequence[MergeResult], since: float
) -> dict[str, Any]:
    """Accepted and falsely accepted hypotheses, and the time to the first correct merge
    of every peer (the report's Table 3.1 columns, for one robot); and the merge cycles
    whose merge in use (``current``) is wrong, which is what misleads the robot."""
    peers = [n for n in names if n != names[i]]
    accepted = false = 0
    first_correct: float | None = None
    for m in merges:
        if not m.accepted:
            continue
        accepted += 1
        errs = merge_errors_deg(truth, i, names, m.rotations)
        wrong = any(e > MERGE_TOL_DEG for e in errs.values())
        false += wrong
        complete = all(p in errs for p in peers)
        if not wrong and complete and first_correct is None:
            first_correct = m.stamp - since
    in_use = wrong_in_use = 0
    first_wrong_in_use: float | None = None
    for m in merges:
        if not m.current:
            continue
        in_use += 1
        if any(e > MERGE_TOL_DEG for e in merge_errors_deg(truth, i, names, m.current).values()):
            wrong_in_use += 1
            if first_wrong_in_use is None:
                first_wrong_in_use = m.stamp - since
    final = merges[-1].current if merges else None
    return {
        "hypotheses": len(merges),
        "accepted": accepted,
        "false_accepted": false,
        "cycles_in_use": in_use,
        "cycles_wrong_in_use": wrong_in_use,
        "first_wrong_in_use_s": first_wrong_in_use,
        "first_correct_s": first_correct,
        "final_rotations_deg": {k: math.degrees(v) for k, v in (final or {}).items()},
        "final_errors_deg": merge_errors_deg(truth, i, names, final or {}),
    }


def own_cpu_s() -> float:
    """CPU seconds this process (the world and its emulators) has used so far."""
    times = os.times()
    return times.user + times.system


def read_proc_usage(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, peak RSS MB) of a live process, from /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(stat[11]) + int(stat[12])) / ticks  # utime, stime
    hwm = next((line for line in status.splitlines() if line.startswith("VmHWM:")), "")
    rss_mb = int(hwm.split()[1]) / 1024 if hwm else 0.0
    return cpu, rss_mb


def mission_stats(rec: Recording, goals_planned: int | None) -> dict[str, Any]:
    """Per robot ``{completed, goals_reached, goals_total, detours, time_s, gave_up}``.

    From the planner's last message on the "mission" topic (``MissionStatus``); ``time_s``
    runs from the mission's start to its end, None while it has not ended. With nothing
    recorded, the goals the robot's config plans and none reached.
    """
    last = rec.missions[-1] if rec.missions else None
    if last is None:
        return {
            "completed": False,
            "goals_reached": 0,
            "goals_total": goals_planned,
            "detours": 0,
            "time_s": None,
            "gave_up": None,
        }
    ended = last.completed or bool(last.gave_up)
    return {
        "completed": last.completed,
        "goals_reached": last.goals_reached,
        "goals_total": last.goals_total or goals_planned,
        "detours": last.detours,
        "time_s": last.time_s(last.stamp) if ended else None,
        "gave_up": last.gave_up or None,
    }


def planned_goals(config_path: Path) -> int | None:
    """How many goals the robot's config plans (``nav.goals``, else ``nav.circle_steps``)."""
    try:
        nav = load_config(config_path, environ={}).nav
    except ConfigError:
        return None
    return len(nav.goals) or nav.circle_steps or None


def write_report(
    out: Path,
    world: World,
    runs: Sequence[RobotRun],
    wall_s: float,
    since: float,
    motion_s: float,
    world_cpu_s: float,
) -> dict[str, Any]:
    """Keep what was measured live in ``run.json``, then score the folder (:func:`score_run`);
    the faults injected and what the simulator's systemd did are in ``events.jsonl``."""
    measured = {
        "wall_s": wall_s,
        "since": since,
        "motion_s": motion_s,
        "world": {
            "cpu_s": world_cpu_s,
            "peak_rss_mb": (read_proc_usage(os.getpid()) or (0.0, 0.0))[1],
            "late_commands": world.late_commands,
        },
        "robots": [
            {
                "name": run.name,
                "directory": os.path.relpath(run.directory, out),
                "exit_code": run.exit_code,
                "cpu_s": run.cpu_s,
                "peak_rss_mb": run.peak_rss_mb,
                "devices": run.devices,
            }
            for run in runs
        ],
    }
    (out / RUN_FILE).write_text(json.dumps(measured, indent=2) + "\n")
    return score_run(out)


def read_run(out: Path, names: Sequence[str]) -> dict[str, Any]:
    """``run.json``, or (a run killed before it was written) what the folder implies."""
    try:
        data = json.loads((out / RUN_FILE).read_text())
    except (OSError, ValueError):
        data = {}
    if not isinstance(data, dict):
        data = {}
    data.setdefault("robots", [{"name": n, "directory": n} for n in names])
    data.setdefault("world", {})
    return data


def score_run(out: Path) -> dict[str, Any]:
    """Score a finished run folder on its own; write report.json, report.md and the PNGs.

    The same folder always gives the same report.json (``robotd sim --rescore``).
    """
    truth = read_truth(out / "truth.jsonl")
    header = truth.header
    if "scene_def" not in header:
        raise SceneError(f"{out / 'truth.jsonl'}: no scene in its header (an older run?)")
    scene = scene_from_json(header["scene_def"])  # type: ignore[arg-type]
    names = truth.names
    run = read_run(out, names)
    wall_s = run.get("wall_s")
    since = run.get("since")
    robots: dict[str, Any] = {}
    recordings: dict[str, Recording] = {}
    for entry in run["robots"]:
        name = entry["name"]
        index = names.index(name)
        directory = out / entry.get("directory", name)
        rec = read_recording(directory / "state")
        recordings[name] = rec
        start = since if since is not None else rec.moving_since or truth.times[0]
        cpu_s = entry.get("cpu_s")
        robots[name] = {
            "exit_code": entry.get("exit_code"),
            "recording_error": rec.error or None,
            "recording_recovered": rec.recovered,
            "slam": slam_errors(truth, index, rec.poses),
            "moving_since_s": None if rec.moving_since is None else rec.moving_since - start,
            "mission": mission_stats(rec, planned_goals(directory / "robotd.yaml")),
            "merge": merge_stats(truth, index, names, rec.merges, rec.moving_since or start),
            "collisions": sum(1 for c in truth.collisions if c.get("robot") == name),
            "cpu_percent": 100.0 * cpu_s / wall_s if wall_s and cpu_s is not None else None,
            "peak_rss_mb": entry.get("peak_rss_mb"),
            "devices": entry.get("devices") or {},
        }
    world = run["world"]
    world_cpu = world.get("cpu_s")
    report: dict[str, Any] = {
        "scene": scene.name,
        "table_scene": scene.table_scene,
        "robots_n": len(names),
        "seed": header.get("seed"),
        "wall_s": wall_s,
        "motion_s": run.get("motion_s"),
        "world": {
            "cpu_percent": 100.0 * world_cpu / wall_s if wall_s and world_cpu is not None else None,
            "peak_rss_mb": world.get("peak_rss_mb"),
            "late_commands": world.get("late_commands"),
            "collisions": [
                {k: c[k] for k in ("t", "robot", "hit", "bumper") if k in c}
                for c in truth.collisions
            ],
        },
        "robots": robots,
    }
    from robotd.sim.fault_scores import faults_section, render_faults
    from robotd.sim.supervisor import read_events

    report["supervision"] = faults_section(
        read_events(out / "events.jsonl"),
        truth,
        names,
        {name: rec.merges for name, rec in recordings.items()},
        {name: rec.poses for name, rec in recordings.items()},
        scene.center,
        since if since is not None else float(truth.times[0]),
    )
    report["summary"] = summarize(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    write_pictures(out, scene, truth, recordings)
    (out / "report.md").write_text(render_markdown(report) + render_faults(report["supervision"]))
    return report


def summarize(report: dict[str, Any]) -> dict[str, Any]:
    """The run in one row (the suite's table): the issue's targets, worst robot first."""
    robots = list(report["robots"].values())
    slam = [r["slam"] for r in robots if r["slam"].get("poses")]
    firsts = [r["merge"]["first_correct_s"] for r in robots]
    found = [f for f in firsts if f is not None]
    return {
        "robots": len(robots),
        "missions_completed": sum(bool(r["mission"]["completed"]) for r in robots),
        "collisions": len(report["world"]["collisions"]),
        "cycles_wrong_in_use": sum(r["merge"]["cycles_wrong_in_use"] for r in robots),
        "false_accepts": sum(r["merge"]["false_accepted"] for r in robots),
        "accepted": sum(r["merge"]["accepted"] for r in robots),
        "slam_mean_m": max((s["trans_mean_m"] for s in slam), default=None),
        "slam_heading_max_deg": max((s["rot_max_deg"] for s in slam), default=None),
        "first_merge_s": sum(found) / len(found) if found else None,
        "robots_merged": len(found),
    }


def write_pictures(out: Path, scene: Scene, truth: Truth, recordings: dict[str, Recording]) -> None:
    grid = rasterize(scene, 0.05)
    trajectories = {name: truth.poses[:, i, :2] for i, name in enumerate(truth.names)}
    render_truth_png(
        out / "truth.png",
        grid,
        trajectories,
        center=scene.center,
        circle_radius_m=scene.circle_radius_m,
        starts=[truth.start(i) for i in range(len(truth.names))],
    )
    from robotd.merge.grid import GridMap
    from robotd.merge.render import merged_png

    for name, rec in recordings.items():
        if rec.last_map is None or rec.center is None:
            continue
        current = rec.merges[-1].current if rec.merges else None
        maps = [GridMap.from_occupancy(rec.last_map, (rec.center.x, rec.center.y), name)]
        rotations = [0.0]
        for peer, angle in sorted((current or {}).items()):
            state = rec.peers.get(peer)
            if state is not None and state.map is not None and state.center is not None:
                maps.append(GridMap.from_occupancy(state.map, state.center, peer))
                rotations.append(angle)
        merged_png(maps, rotations, out / f"merged_{name}.png", scale=3)


def _fmt(value: Any, spec: str = ".2f", none: str = "–") -> str:
    if value is None:
        return none
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


def render_markdown(report: dict[str, Any]) -> str:
    wall = report.get("wall_s")
    lines = [
        f"# robotd sim: scene `{report['scene']}`, {report['robots_n']} robots",
        "",
        f"Seed {report['seed']}; wall time {_fmt(wall, '.0f', 'unknown')} s. Every figure "
        "below is measured against the world's ground truth (truth.jsonl).",
        "",
        "## Missions",
        "",
        "| robot | completed | goals reached | detours | time s |",
        "| --- | --- | --- | --- | --- |",
    ]
    unfinished = []
    for name, r in report["robots"].items():
        m = r["mission"]
        total = _fmt(m["goals_total"], "d", "?")
        lines.append(
            f"| {name} | {'yes' if m['completed'] else '**no**'} | "
            f"{m['goals_reached']} of {total} | {m['detours']} | {_fmt(m['time_s'], '.0f')} |"
        )
        if not m["completed"]:
            why = f"; gave up: {m['gave_up']}" if m.get("gave_up") else ""
            unfinished.append(
                f"**{name} did not complete its mission**: {m['goals_reached']} of {total} "
                f"goals reached{why}."
            )
    lines += ["", *(unfinished or ["Every robot completed its mission."]), ""]
    lines += [
        "## SLAM trajectory error (map frame)",
        "",
        "| robot | poses | trans mean m | trans max m | final m | rot mean ° | rot max ° |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in report["robots"].items():
        s = r["slam"]
        lines.append(
            f"| {name} | {s.get('poses', 0)} | {_fmt(s.get('trans_mean_m'), '.3f')} | "
            f"{_fmt(s.get('trans_max_m'), '.3f')} | {_fmt(s.get('trans_final_m'), '.3f')} | "
            f"{_fmt(s.get('rot_mean_deg'))} | {_fmt(s.get('rot_max_deg'))} |"
        )
    lines += [
        "",
        "## Map merging",
        "",
        "A cycle with a wrong merge in use is one whose merge in use (`MergeResult.current`, "
        f"what the robot navigates and fuses with) has a peer more than {MERGE_TOL_DEG:.0f}° "
        "off the truth.",
        "",
        "| robot | hypotheses | accepted | falsely accepted | cycles with a merge in use | "
        "with a wrong merge in use | first correct merge s | final rotation errors ° |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in report["robots"].items():
        m = r["merge"]
        errs = ", ".join(f"{k} {v:.2f}" for k, v in sorted(m["final_errors_deg"].items()))
        wrong = m["cycles_wrong_in_use"]
        lines.append(
            f"| {name} | {m['hypotheses']} | {m['accepted']} | {m['false_accepted']} | "
            f"{m['cycles_in_use']} | {f'**{wrong}**' if wrong else 0} | "
            f"{_fmt(m['first_correct_s'], '.1f', 'never')} | {errs or '–'} |"
        )
    lines += [
        "",
        "## Processes",
        "",
        "| process | CPU % of one core | peak RSS MB | exit code | collisions | "
        "lidar revolutions/s | base packets/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in report["robots"].items():
        dev = r.get("devices") or {}
        lines.append(
            f"| {name} | {_fmt(r['cpu_percent'], '.1f')} | {_fmt(r['peak_rss_mb'], '.0f')} | "
            f"{_fmt(r['exit_code'])} | {r['collisions']} | {_fmt(dev.get('lidar_hz'))} | "
            f"{_fmt(dev.get('base_hz'), '.1f')} |"
        )
    w = report["world"]
    lines.append(
        f"| world + emulators | {_fmt(w['cpu_percent'], '.1f')} | "
        f"{_fmt(w['peak_rss_mb'], '.0f')} | – | {len(w['collisions'])} in all | – | – |"
    )
    lines += [
        "",
        f"Late commands (the world lagging real time): {_fmt(w['late_commands'])}. The "
        "devices' nominal rates are 5.5 revolutions/s and 50 packets/s (averaged here over "
        "the whole run, start-up included).",
        "",
        "Pictures: `truth.png` (ground truth and trajectories), `merged_<robot>.png` "
        "(each robot's final merged map, report colour scheme, Fig. 3.15).",
        "",
    ]
    notes = [
        f"- {name}: {line}"
        for name, r in report["robots"].items()
        for line in ([r["recording_error"]] if r.get("recording_error") else [])
        + r.get("recording_recovered", [])
    ]
    if notes:
        lines += ["## Recordings", "", *notes, ""]
    return "\n".join(lines)


def write_table(out: Path, reports: Sequence[dict[str, Any]]) -> None:
    """The equivalent of Table 3.1 over the eight scenes, beside the report's figures."""
    rows = [
        "# robotd sim --world all: Table 3.1, measured",
        "",
        "Accepted matches and false positives are summed over the robots; time to first "
        "match is the mean, over the robots that found one, of the time from the start of "
        "their motion to their first correct merge of all peers, and how many robots found "
        "one. The report's own figures (real robots, 2016) are in brackets.",
        "",
        "| scene | accepted | false positives | % false validation | time to first match s |",
        "| --- | --- | --- | --- | --- |",
    ]
    summary = []
    for rep in reports:
        robots = rep["robots"].values()
        acc = sum(r["merge"]["accepted"] for r in robots)
        fp = sum(r["merge"]["false_accepted"] for r in robots)
        firsts = [r["merge"]["first_correct_s"] for r in robots]
        known = [f for f in firsts if f is not None]
        mean_first = sum(known) / len(known) if known else None
        pct = 100.0 * fp / acc if acc else 0.0
        ref = REPORT_TABLE_3_1.get(rep.get("table_scene") or 0)
        label = f"{rep.get('table_scene') or '-'} - {ref[0] if ref else rep['scene']}"
        ref_first = _fmt(ref[4], ".0f", "n.A.") if ref else "–"
        rows.append(
            f"| {label} | {acc} ({ref[1] if ref else '–'}) | {fp} ({ref[2] if ref else '–'}) | "
            f"{pct:.1f} ({ref[3] if ref else '–'}) | "
            f"{_fmt(mean_first, '.1f', 'never')} ({ref_first}); "
            f"{len(known)}/{len(firsts)} robots |"
        )
        summary.append(
            {
                "scene": rep["scene"],
                "table_scene": rep.get("table_scene"),
                "accepted": acc,
                "false_positives": fp,
                "false_validation_percent": pct,
                "time_to_first_match_s": mean_first,
                "robots_with_a_match": len(known),
                "report": ref,
            }
        )
    (out / "table.md").write_text("\n".join(rows) + "\n")
    (out / "table.json").write_text(json.dumps(summary, indent=2) + "\n")
