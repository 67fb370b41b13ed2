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

from robotd.config import ConfigError, parse_config
from robotd.frames import Pose2D
from robotd.messages import MergeResult, PoseStamped
from robotd.sim.fleet_files import (
    SHIPPED_CONFIGS,
    default_duration,
    free_tcp_ports,
    load_template,
    robot_config,
    template_paths,
)
from robotd.sim.launcher import FAULT_RECOVERY_S, run_over
from robotd.sim.report import merge_stats
from robotd.sim.truth import Truth, slam_errors
from robotd.sim.units import RobotRun
from tests.support import ROOT


def truth_two_robots() -> Truth:
    """Robot 0 starts at the origin facing +x, robot 1 is turned by 120°; both drive +x."""
    times = np.linspace(0.0, 10.0, 11)
    poses = np.zeros((11, 2, 3))
    poses[:, 0, 0] = 0.1 * times
    poses[:, 1, 0] = 1.0
    poses[:, 1, 2] = math.radians(120)
    header = {"robots": [{"start": [0.0, 0.0, 0.0]}, {"start": [1.0, 0.0, math.radians(120)]}]}
    return Truth(header, times, poses, [])


def test_the_simulator_runs_the_shipped_configs(tmp_path: Path) -> None:
    """Issue 15: the sim wrote its own SLAM settings; now only the name, ports, hosts, key
    and paths differ from what ships, and a fourth robot runs lyon's config."""
    names = ["lyon", "nevers", "auckland", "robot4"]
    ports = free_tcp_ports(len(names))
    runs = [RobotRun(i, name, tmp_path / name, ports[i]) for i, name in enumerate(names)]
    templates = template_paths(names, None)
    assert templates["robot4"] == templates["lyon"] == SHIPPED_CONFIGS / "lyon.yaml"
    assert templates["nevers"] == SHIPPED_CONFIGS / "nevers.yaml"
    for run in runs:
        shipped = load_template(templates[run.name])
        peers = [(p.name, p.port) for p in runs if p is not run]
        cfg = parse_config(robot_config(shipped, run, peers, tmp_path / "key", True), environ={})
        assert cfg.name == run.name
        assert cfg.state_dir == run.state_dir
        assert cfg.devices.lidar.port == str(run.directory / "rplidar")
        assert cfg.devices.base.port == str(run.directory / "kobuki")
        assert {p.port for p in cfg.net.peers} == set(ports) - {run.port}
        assert {p.host for p in cfg.net.peers} == {"127.0.0.1"}
        assert cfg.net.listen_port == run.port
        assert "record" in cfg.pipeline
        ship = parse_config(shipped, environ={})
        assert [o.name for o in ship.net.operators] == ["operator"]
        assert cfg.net.operators == []  # the shipped station's key is not on this machine
        assert cfg.slam == ship.slam
        assert cfg.nav == ship.nav
        assert cfg.merge == ship.merge
        assert cfg.devices.base.model_copy(update={"port": "/dev/kobuki"}) == ship.devices.base
        assert [n for n in cfg.pipeline if n != "record"] == [
            n for n in ship.pipeline if n != "record"
        ]
    assert len(set(ports)) == len(names)


def test_a_fault_schedule_that_outlasts_the_missions_is_played_to_its_end() -> None:
    """Issue 13: the standard fault run ended when the missions did, at 93 s, and the 7
    faults scheduled later were never injected, without a word. Now the run goes on until
    the last fault has ended, and FAULT_RECOVERY_S more for the robots it hit."""
    assert not run_over(50.0, None, False, None)  # missions under way
    assert run_over(93.0, 93.0, False, None)  # no faults: over with the missions
    assert not run_over(93.0, 93.0, True, None)  # faults still scheduled: go on
    assert not run_over(126.0 + FAULT_RECOVERY_S - 0.1, 93.0, True, 126.0)
    assert run_over(126.0 + FAULT_RECOVERY_S, 93.0, True, 126.0)
    assert run_over(93.0, 93.0, True, 80.0)  # the schedule ended first: no wait


def test_a_config_template_keeps_its_settings_and_gets_its_own_paths(tmp_path: Path) -> None:
    template = tmp_path / "mine.yaml"
    template.write_text(
        "name: someone\nstate_dir: /var/lib/elsewhere\n"
        "pipeline: [kobuki, rplidar, slam, safety, center, nav, planner, ctl, peers, record]\n"
        "slam: {particles: 12, linearUpdate: 0.3}\n"
        "nav: {control_socket: /run/robotd.sock}\nrecord: {directory: /var/log/rec}\n"
    )
    run = RobotRun(0, "lyon", tmp_path / "lyon", 4711)
    cfg = parse_config(
        robot_config(load_template(template), run, [], tmp_path / "key", False), environ={}
    )
    assert (cfg.slam.particles, cfg.slam.linearUpdate) == (12, 0.3)
    assert cfg.resolve(Path(cfg.nav.control_socket)) == run.ctl_socket
    assert cfg.resolve(cfg.record.directory) == run.state_dir / "recordings"
    assert "record" not in cfg.pipeline  # --no-record
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: x\nslam: {particles: 0}\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: slam\.particles"):
        load_template(broken)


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


@pytest.mark.e2e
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


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_killed_and_frozen_daemons_are_stopped_restarted_and_back_on_their_circles(
    tmp_path: Path,
) -> None:
    """Issue 13 through the real CLI: lyon gets kill -9 and nevers SIGSTOP mid-circle. The
    simulator's systemd stops each base (`robotd base stop`), aborts the frozen one on its
    watchdog, restarts both, and each drives its circle again with its centre restored;
    nothing of the run is left behind."""
    faults = tmp_path / "faults.yaml"
    faults.write_text(
        "faults:\n"
        "  - {robot: lyon, at: 25, kind: kill}\n"
        "  - {robot: nevers, at: 25, kind: stop, duration: 6}\n"
    )
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "robotd", "sim", "--robots", "2", "--duration", "70"]
    result = subprocess.run(
        [*command, "--faults", str(faults), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=850,
        env=env,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    supervision = json.loads((out / "report.json").read_text())["supervision"]
    rows = {row["robot"]: row for row in supervision["faults"]}
    robots = supervision["robots"]
    assert robots["lyon"]["deaths"][0] == "killed by SIGKILL"
    assert robots["nevers"]["watchdog_timeouts"] == 1
    # The abort comes with SIGCONT (sim/supervisor.py), so the daemon's threads run again
    # while faulthandler (PYTHONFAULTHANDLER=1, as in the unit) prints their stacks; walking
    # a stack that changes meanwhile can end the dump in a segfault (CI saw it once)
    assert robots["nevers"]["deaths"][0] in {"killed by SIGABRT", "killed by SIGSEGV"}
    for name in ("lyon", "nevers"):
        row = rows[name]
        assert robots[name]["starts"] == 2, name
        assert robots[name]["base_stops_failed"] == 0, name
        assert row["still_after_s"] is not None, name  # the base stopped...
        assert row["restarts"] == 1, name
        assert row["driving_after_s"] is not None, name  # ...and drives its circle again
        assert "centre restored" in (out / name / "daemon.log").read_text(), name
    assert supervision["leftover_processes"] == []
    assert "## Supervision and faults" in (out / "report.md").read_text()


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_mission_not_completed_in_time_is_a_failure(tmp_path: Path) -> None:
    """Issue 15: the run ended on time with a circle unfinished and said nothing; without
    --duration it runs until every mission is completed, and a timeout fails the run."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "robotd", "sim", "--robots", "1", "--timeout", "15"]
    result = subprocess.run(
        [*command, "--no-record", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=550,
        env=env,
        check=False,
    )
    assert result.returncode == 1, result.stderr[-3000:]
    assert "mission failed: timeout after 15 s: lyon" in result.stderr
    outcome = json.loads((out / "report.json").read_text())["supervision"]["outcome"]
    assert outcome["ok"] is False
    assert outcome["why"].startswith("timeout after 15 s: lyon")
