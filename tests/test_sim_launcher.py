"""`robotd sim`: generated configs, scoring against truth, and one short mission end to end."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd.config import parse_config
from robotd.frames import Pose2D
from robotd.messages import MergeResult, PoseStamped
from robotd.sim.launcher import RobotRun, default_duration, free_tcp_ports, robot_config
from robotd.sim.report import merge_stats, slam_errors
from robotd.sim.world import Truth

ROOT = Path(__file__).resolve().parents[1]


def truth_two_robots() -> Truth:
    """Robot 0 starts at the origin facing +x, robot 1 is turned by 120°; both drive +x."""
    times = np.linspace(0.0, 10.0, 11)
    poses = np.zeros((11, 2, 3))
    poses[:, 0, 0] = 0.1 * times
    poses[:, 1, 0] = 1.0
    poses[:, 1, 2] = math.radians(120)
    header = {"robots": [{"start": [0.0, 0.0, 0.0]}, {"start": [1.0, 0.0, math.radians(120)]}]}
    return Truth(header, times, poses, [])


def test_generated_configs_are_valid_and_peer_each_other(tmp_path: Path) -> None:
    ports = free_tcp_ports(3)
    runs = [
        RobotRun(i, name, tmp_path / name, ports[i], None)  # type: ignore[arg-type]
        for i, name in enumerate(["lyon", "nevers", "auckland"])
    ]
    for run in runs:
        cfg = parse_config(robot_config(run, runs, tmp_path / "fleet.key", True), environ={})
        assert cfg.devices.lidar.port == str(run.directory / "rplidar")
        assert {p.port for p in cfg.net.peers} == set(ports) - {run.port}
        assert "record" in cfg.pipeline
    assert len(set(ports)) == 3


def test_default_duration_covers_a_circle() -> None:
    assert default_duration(1.5, 0.15) > 2 * math.pi * 1.5 / 0.15


def test_slam_error_is_measured_in_the_map_frame() -> None:
    truth = truth_two_robots()
    # Robot 1 drives nowhere; in its map frame it stays at the origin.
    exact = [PoseStamped(t, Pose2D()) for t in (1.0, 2.0, 3.0)]
    assert slam_errors(truth, 1, exact)["trans_max_m"] == pytest.approx(0.0, abs=1e-12)
    off = [PoseStamped(t, Pose2D(0.1 * t + 0.05, 0.0, math.radians(1))) for t in (1.0, 2.0)]
    err = slam_errors(truth, 0, off)
    assert err["trans_mean_m"] == pytest.approx(0.05)
    assert err["rot_max_deg"] == pytest.approx(1.0)
    assert slam_errors(truth, 0, [PoseStamped(99.0, Pose2D())]) == {"poses": 0}


def test_merge_stats_count_false_accepts_and_first_correct_merge() -> None:
    truth = truth_two_robots()
    true = math.radians(120)

    def result(t: float, accepted: bool, angle: float) -> MergeResult:
        rot = {"r1": angle}
        return MergeResult(t, accepted, rot, {}, "similarity", "", 1.0, rot if accepted else None)

    merges = [
        result(2.0, False, true),
        result(3.0, True, true + math.pi),  # the 180° flip: a false accept
        result(5.0, True, true + math.radians(1.0)),
        result(6.0, True, true),
    ]
    stats = merge_stats(truth, 0, ["r0", "r1"], merges, since=1.0)
    assert stats["hypotheses"] == 4
    assert stats["accepted"] == 3
    assert stats["false_accepted"] == 1
    assert stats["first_correct_s"] == pytest.approx(4.0)
    assert stats["final_errors_deg"]["r1"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.timeout(600)
def test_short_mission_end_to_end(tmp_path: Path) -> None:
    """Two robots for half a minute: daemons start on the emulated devices, SLAM, merge and
    record, and the report scores every robot against the truth; a station (--station)
    serves Foxglove and reaches both robots over the operator link. (On a fresh checkout the
    first SLAM update waits for numba to compile, which eats into the 30 s.)"""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "robotd",
            "sim",
            "--robots",
            "2",
            "--duration",
            "30",
            "--out",
            "run",  # relative, as `make demo` passes it
            "--station",
        ],
        capture_output=True,
        text=True,
        timeout=550,
        env=env,
        cwd=tmp_path,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert set(report["robots"]) == {"lyon", "nevers"}
    for name, robot in report["robots"].items():
        assert robot["exit_code"] == 0, name
        assert robot["recording_error"] is None
        assert robot["slam"]["poses"] > 5
        assert robot["slam"]["trans_max_m"] < 0.5
        assert robot["collisions"] == 0
        assert robot["merge"]["hypotheses"] > 0  # the peers' maps arrived and were tried
        assert robot["cpu_percent"] > 0
        assert (out / f"merged_{name}.png").exists()
    assert report["world"]["late_commands"] == 0
    assert (out / "truth.png").exists()
    assert "SLAM trajectory error" in (out / "report.md").read_text()
    assert "station: ws://127.0.0.1:" in result.stderr
    log = (out / "station.log").read_text().splitlines()
    links = [json.loads(line[line.index("{") :]) for line in log if '"robot link"' in line]
    up = {e["robot"] for e in links if e["state"] == "up"}
    assert up == {"lyon", "nevers"}
