"""The sim report: missions, merges in use, the markdown's plain words, the suite's table,
and a run folder scored again on its own (through the real CLI)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd.messages import MergeResult, MissionStatus, NavState, NavStatus
from robotd.sim.report import Recording, merge_stats, mission_stats, render_markdown
from robotd.sim.suite import Case, case_row, render_table
from robotd.sim.truth import Truth
from tests.support import ROOT


def truth_two_robots() -> Truth:
    """Robot 1 starts turned by 120° from robot 0."""
    times = np.linspace(0.0, 10.0, 11)
    poses = np.zeros((11, 2, 3))
    header = {
        "robots": [
            {"name": "r0", "start": [0.0, 0.0, 0.0]},
            {"name": "r1", "start": [1.0, 0.0, math.radians(120)]},
        ]
    }
    return Truth(header, times, poses, [])


def merge(t: float, accepted: bool, angle: float, current: float | None) -> MergeResult:
    return MergeResult(
        t,
        accepted,
        {"r1": angle},
        {},
        "similarity",
        "",
        1.0,
        None if current is None else {"r1": current},
    )


def test_cycles_with_a_wrong_merge_in_use_are_counted_even_when_rejected() -> None:
    true = math.radians(120)
    flip = true + math.pi
    merges = [
        merge(2.0, False, true, None),  # nothing in use yet
        merge(3.0, True, flip, flip),  # a false accept, taken into use
        merge(4.0, False, true, flip),  # rejected: the wrong merge stays in use
        merge(5.0, False, true, flip),
        merge(6.0, True, true, true),  # corrected
        merge(7.0, False, flip, true),  # a wrong hypothesis rejected: the right one in use
    ]
    stats = merge_stats(truth_two_robots(), 0, ["r0", "r1"], merges, since=1.0)
    assert stats["false_accepted"] == 1
    assert stats["cycles_in_use"] == 5
    assert stats["cycles_wrong_in_use"] == 3
    assert stats["first_wrong_in_use_s"] == pytest.approx(2.0)
    assert stats["final_errors_deg"]["r1"] == pytest.approx(0.0, abs=1e-9)


def status(t: float, state: NavState, goal: int) -> NavStatus:
    return NavStatus(t, state, 1.5, 0.0, goal)


def test_mission_from_the_planners_last_mission_state() -> None:
    rec = Recording()
    rec.missions = [
        MissionStatus(10.0 + k, k, 8, detours=k // 4, started=9.0) for k in range(8)
    ] + [MissionStatus(22.0, 8, 8, detours=2, completed=True, started=9.0, finished=22.0)]
    assert mission_stats(rec, goals_planned=8) == {
        "completed": True,
        "goals_reached": 8,
        "goals_total": 8,
        "detours": 2,
        "time_s": pytest.approx(13.0),
        "gave_up": None,
    }
    rec.missions = [MissionStatus(20.0, 3, 8, 1, gave_up="blocked both ways", started=9.0)]
    stuck = mission_stats(rec, goals_planned=8)
    assert (stuck["completed"], stuck["goals_reached"], stuck["time_s"]) == (False, 3, 11.0)
    assert stuck["gave_up"] == "blocked both ways"
    rec.missions = [MissionStatus(20.0, 3, 8, started=9.0)]  # still under way: no time yet
    assert mission_stats(rec, goals_planned=8)["time_s"] is None
    # Nothing recorded: the goals the config plans, none reached.
    nothing = mission_stats(Recording(), goals_planned=8)
    assert (nothing["completed"], nothing["goals_reached"], nothing["goals_total"]) == (
        False,
        0,
        8,
    )


def sample_report(completed: bool, wrong: int) -> dict[str, object]:
    robot = {
        "exit_code": 0,
        "slam": {"poses": 0},
        "mission": {
            "completed": completed,
            "goals_reached": 8 if completed else 5,
            "goals_total": 8,
            "detours": 1,
            "time_s": 90.0 if completed else None,
            "gave_up": None if completed else "blocked both ways",
        },
        "merge": {
            "hypotheses": 10,
            "accepted": 4,
            "false_accepted": 1,
            "cycles_in_use": 8,
            "cycles_wrong_in_use": wrong,
            "first_correct_s": None,
            "final_errors_deg": {},
        },
        "collisions": 0,
        "cpu_percent": None,
        "peak_rss_mb": None,
        "devices": {},
    }
    world = {"cpu_percent": None, "peak_rss_mb": None, "late_commands": 0, "collisions": []}
    return {
        "scene": "l_room",
        "robots_n": 1,
        "seed": 3,
        "wall_s": None,
        "robots": {"lyon": robot},
        "world": world,
    }


def test_markdown_says_plainly_who_did_not_complete() -> None:
    text = render_markdown(sample_report(completed=False, wrong=3))
    assert "**lyon did not complete its mission**: 5 of 8 goals reached" in text
    assert "blocked both ways" in text
    assert "| lyon | 10 | 4 | 1 | 8 | **3** |" in text
    ok = render_markdown(sample_report(completed=True, wrong=0))
    assert "Every robot completed its mission." in ok


def test_suite_table_rows_and_half_totals() -> None:
    summary = {
        "robots": 3,
        "missions_completed": 2,
        "collisions": 1,
        "cycles_wrong_in_use": 4,
        "false_accepts": 2,
        "accepted": 30,
        "slam_mean_m": 0.041,
        "slam_heading_max_deg": 3.5,
        "first_merge_s": 42.0,
        "robots_merged": 3,
    }
    a = Case("l_room", 3, 2, "tune", ())
    b = Case("stadium", 6, 30, "holdout", ())
    rows = [case_row(a, {"summary": summary}), case_row(b, None, "error: no READY")]
    table = render_table(rows)
    assert "| l_room-3r-s2 | tune | 3 | 2/3 | 1 | 4 | 2 (30) | 0.041 | 3.5 | 42 (3/3) |" in table
    assert "| stadium-6r-s30 | holdout | 6 | error: no READY |" in table
    assert "| **tune: 1 cases** | tune | 3 | 2/3 | 1 | 4 | 2 (30) | 0.041 | 3.5 | |" in table
    assert "holdout: " not in table  # no finished holdout case, no total


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_suite_case_resumes_and_rescores(tmp_path: Path) -> None:
    """One library case through the real CLI, cut short: its folder holds everything the
    scorer needs, so --rescore (from another working directory) writes report.json byte
    for byte again; a second --suite finds the case done and does not run it. (Short
    names: the control sockets' paths must stay within AF_UNIX's 108 bytes.)"""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def sim(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "robotd", "sim", *args],
            capture_output=True,
            text=True,
            timeout=800,
            env=env,
            cwd=tmp_path,
            check=False,
        )

    out = tmp_path / "s"
    first = sim("--suite", "corridor-2r-s4", "--duration", "15", "--out", "s")
    assert first.returncode == 0, first.stderr[-3000:]
    case = out / "corridor-2r-s4"
    report = (case / "report.json").read_text()
    data = json.loads(report)
    assert data["scene"] == "corridor"
    assert data["seed"] == 4
    for robot in data["robots"].values():
        assert robot["mission"]["goals_total"] == 8
        assert robot["mission"]["completed"] is False  # 15 s is not a circle
        assert robot["merge"]["cycles_wrong_in_use"] >= 0
    assert "did not complete its mission" in (case / "report.md").read_text()
    assert "| corridor-2r-s4 | tune | 2 | 0/2 |" in first.stdout
    assert (out / "suite.md").read_text().count("| corridor-2r-s4 |") == 1

    (case / "report.json").write_text("{}")
    (case / "truth.png").unlink()
    moved = tmp_path / "m"
    case.rename(moved)
    again = sim("--rescore", str(moved))
    assert again.returncode == 0, again.stderr[-3000:]
    assert (moved / "report.json").read_text() == report
    assert (moved / "truth.png").exists()

    moved.rename(case)
    resumed = sim("--suite", "corridor-2r-s4", "--out", "s")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "1 done already" in resumed.stderr
    assert (case / "report.json").read_text() == report
