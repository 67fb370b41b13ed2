"""Score a simulated mission against the world's ground truth: report.json, report.md, PNGs.

Every number comes from the robots' own recordings (what each daemon published: poses,
merge results, maps) compared with the truth log the world wrote; nothing is taken from the
daemons' word about themselves. SLAM error is measured in each robot's map frame (its start
pose); a merge is correct when every rotation is within ``MERGE_TOL_DEG`` of the true one
(the merge cases' criterion).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from robotd.frames import wrap_angle
from robotd.messages import (
    MergeResult,
    NavState,
    NavStatus,
    OccupancyGrid,
    PeerState,
    PoseStamped,
    SceneCenter,
)
from robotd.record.reader import RecordingError, read_messages
from robotd.sim.truth import rasterize, render_truth_png
from robotd.sim.world import Truth, read_truth

if TYPE_CHECKING:
    from robotd.sim.launcher import RobotRun
    from robotd.sim.world import World

FloatArray = npt.NDArray[np.float64]
MERGE_TOL_DEG = 2.0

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
    error: str = ""


def read_recording(state_dir: Path) -> Recording:
    rec = Recording()
    paths = sorted((state_dir / "recordings").glob("*.mcap"))
    if not paths:
        rec.error = f"no recording under {state_dir / 'recordings'}"
        return rec
    try:
        topics = {"pose", "merge", "map", "center", "peer_state", "nav_status"}
        for item in read_messages(paths, topics):
            msg = item.msg
            if isinstance(msg, NavStatus):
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
    return rec


def slam_errors(truth: Truth, i: int, poses: Sequence[PoseStamped]) -> dict[str, Any]:
    """Trajectory error of robot i's SLAM poses against the truth, in its map frame."""
    if not poses:
        return {"poses": 0}
    t = np.array([p.stamp for p in poses])
    inside = (t >= truth.times[0]) & (t <= truth.times[-1])
    t = t[inside]
    est = np.array([[p.pose.x, p.pose.y, p.pose.theta] for p in poses])[inside]
    if len(t) == 0:
        return {"poses": 0}
    ref = truth.in_map_frame(i, truth.pose_at(i, t))
    dxy = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    dth = np.degrees(np.abs((est[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return {
        "poses": len(t),
        "trans_mean_m": float(dxy.mean()),
        "trans_rms_m": float(np.sqrt((dxy**2).mean())),
        "trans_max_m": float(dxy.max()),
        "trans_final_m": float(dxy[-1]),
        "rot_mean_deg": float(dth.mean()),
        "rot_max_deg": float(dth.max()),
        "rot_final_deg": float(dth[-1]),
    }


def merge_errors_deg(
    truth: Truth, i: int, names: Sequence[str], rotations: dict[str, float]
) -> dict[str, float]:
    out = {}
    for peer, angle in rotations.items():
        if peer in names:
            true = truth.merge_angle(i, names.index(peer))
            out[peer] = abs(math.degrees(wrap_angle(angle - true)))
    return out


def merge_stats(
    truth: Truth, i: int, names: Sequence[str], merges: Sequence[MergeResult], since: float
) -> dict[str, Any]:
    """Accepted and falsely accepted hypotheses, and the time to the first correct merge
    of every peer (the report's Table 3.1 columns, for one robot)."""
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
    final = merges[-1].current if merges else None
    return {
        "hypotheses": len(merges),
        "accepted": accepted,
        "false_accepted": false,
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


def write_report(
    out: Path,
    world: World,
    runs: Sequence[RobotRun],
    wall_s: float,
    since: float,
    motion_s: float,
    world_cpu_s: float,
) -> dict[str, Any]:
    """Score the mission, write report.json, report.md and the PNGs; return the report."""
    truth = read_truth(out / "truth.jsonl")
    names = list(world.names)
    robots: dict[str, Any] = {}
    recordings: dict[str, Recording] = {}
    for run in runs:
        rec = read_recording(run.state_dir)
        recordings[run.name] = rec
        robots[run.name] = {
            "exit_code": run.exit_code,
            "recording_error": rec.error or None,
            "slam": slam_errors(truth, run.index, rec.poses),
            "moving_since_s": None if rec.moving_since is None else rec.moving_since - since,
            "merge": merge_stats(truth, run.index, names, rec.merges, rec.moving_since or since),
            "collisions": sum(1 for c in truth.collisions if c.get("robot") == run.name),
            "cpu_percent": 100.0 * run.cpu_s / wall_s if wall_s > 0 else None,
            "peak_rss_mb": run.peak_rss_mb,
            "devices": run.devices,
        }
    report = {
        "scene": world.scene.name,
        "table_scene": world.scene.table_scene,
        "robots_n": len(names),
        "seed": world.seed,
        "wall_s": wall_s,
        "motion_s": motion_s,
        "world": {
            "cpu_percent": 100.0 * world_cpu_s / wall_s if wall_s > 0 else None,
            "peak_rss_mb": (read_proc_usage(os.getpid()) or (0.0, 0.0))[1],
            "late_commands": world.late_commands,
            "collisions": [
                {k: c[k] for k in ("t", "robot", "hit", "bumper") if k in c}
                for c in truth.collisions
            ],
        },
        "robots": robots,
    }
    from robotd.sim.faults import faults_section, render_faults
    from robotd.sim.supervisor import read_events

    supervision = faults_section(
        read_events(out / "events.jsonl"),
        truth,
        names,
        {name: rec.merges for name, rec in recordings.items()},
        {name: rec.poses for name, rec in recordings.items()},
        world.scene.center,
        since,
    )
    report["supervision"] = supervision
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    write_pictures(out, world, truth, recordings)
    (out / "report.md").write_text(render_markdown(report) + render_faults(supervision))
    return report


def write_pictures(out: Path, world: World, truth: Truth, recordings: dict[str, Recording]) -> None:
    grid = rasterize(world.scene, 0.05)
    trajectories = {name: truth.poses[:, i, :2] for i, name in enumerate(world.names)}
    render_truth_png(
        out / "truth.png",
        grid,
        trajectories,
        center=world.scene.center,
        circle_radius_m=world.scene.circle_radius_m,
        starts=world.start_poses,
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
    lines = [
        f"# robotd sim: scene `{report['scene']}`, {report['robots_n']} robots",
        "",
        f"Seed {report['seed']}; wall time {report['wall_s']:.0f} s. Every figure below is "
        "measured against the world's ground truth (truth.jsonl).",
        "",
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
        "| robot | hypotheses | accepted | falsely accepted | first correct merge s | "
        "final rotation errors ° |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in report["robots"].items():
        m = r["merge"]
        errs = ", ".join(f"{k} {v:.2f}" for k, v in sorted(m["final_errors_deg"].items()))
        lines.append(
            f"| {name} | {m['hypotheses']} | {m['accepted']} | {m['false_accepted']} | "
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
        f"Late commands (the world lagging real time): {w['late_commands']}. The devices' "
        "nominal rates are 5.5 revolutions/s and 50 packets/s (averaged here over the whole "
        "run, start-up included).",
        "",
        "Pictures: `truth.png` (ground truth and trajectories), `merged_<robot>.png` "
        "(each robot's final merged map, report colour scheme, Fig. 3.15).",
        "",
    ]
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
