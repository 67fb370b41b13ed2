"""Fault schedules, the peer-link proxies on real loopback sockets, and the scoring of a
fault against a ground truth whose answer is known."""

from __future__ import annotations

import asyncio
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robotd.config import ConfigError
from robotd.frames import Pose2D
from robotd.messages import MergeResult, PoseStamped
from robotd.sim.fault_scores import (
    Motion,
    faults_section,
    in_use_at,
    merge_timeline,
    render_faults,
)
from robotd.sim.faults import PeerLinks, load_faults
from robotd.sim.truth import Truth
from tests.support import ROOT

NAMES = ["lyon", "nevers", "auckland"]


def test_the_standard_run_gives_every_robot_every_fault_once() -> None:
    faults = load_faults(ROOT / "configs" / "faults" / "standard.yaml", NAMES)
    kinds = {"kill", "stop", "lidar_unplug", "base_unplug", "peers_cut", "noise"}
    for name in NAMES:
        assert Counter(f.kind for f in faults if f.robot == name) == dict.fromkeys(kinds, 1)
    assert [f.at for f in faults] == sorted(f.at for f in faults)


def test_a_bad_schedule_is_named_line_by_line(tmp_path: Path) -> None:
    path = tmp_path / "f.yaml"
    path.write_text(
        "faults:\n"
        "  - {robot: lyon, at: 1, kind: kill, duration: 2}\n"
        "  - {robot: lyon, at: 1, kind: noise, duration: 2}\n"
        "  - {robot: lyon, at: -1, kind: stop, duration: 2}\n"
        "  - {robot: lyon, at: 1, kind: melt}\n"
    )
    with pytest.raises(ConfigError) as info:
        load_faults(path, NAMES)
    lines = info.value.lines
    assert lines[0] == f"{path}: faults.0: Value error, a kill has no duration"
    assert "faults.1: Value error, port is for noise" in lines[1]
    assert "faults.2.at: Input should be greater than or equal to 0" in lines[2]
    assert "faults.3.kind: Input should be" in lines[3]
    path.write_text("faults:\n  - {robot: paris, at: 1, kind: kill}\n")
    with pytest.raises(ConfigError, match=r"faults\.0\.robot: no robot 'paris' in this run"):
        load_faults(path, NAMES)


class Server:
    """A robot's listening port: what arrives, per connection."""

    def __init__(self) -> None:
        self.received: list[bytes] = []
        self.accepted = 0
        self.changed = asyncio.Event()

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        self.changed.set()
        while data := await reader.read(1024):
            self.received.append(data)
            self.changed.set()
            writer.write(data)  # an echo: the dialler sees what got through
            await writer.drain()
        writer.close()

    async def wait(self, predicate: Any) -> None:
        async with asyncio.timeout(10):
            while not predicate():
                self.changed.clear()
                await self.changed.wait()


async def test_a_cut_robot_exchanges_nothing_and_its_links_resume_when_healed() -> None:
    servers = {n: Server() for n in NAMES}
    listening = {
        n: await asyncio.start_server(s.handle, "127.0.0.1", 0) for n, s in servers.items()
    }
    links = PeerLinks({n: srv.sockets[0].getsockname()[1] for n, srv in listening.items()})
    await links.start()
    writers: list[asyncio.StreamWriter] = []
    try:
        lyon_r, lyon_w = await asyncio.open_connection("127.0.0.1", links.port("lyon", "nevers"))
        auck_r, auck_w = await asyncio.open_connection(
            "127.0.0.1", links.port("auckland", "nevers")
        )
        writers += [lyon_w, auck_w]
        lyon_w.write(b"a")
        assert await lyon_r.readexactly(1) == b"a"
        links.cut("lyon")
        lyon_w.write(b"b")
        _, held_w = await asyncio.open_connection("127.0.0.1", links.port("lyon", "nevers"))
        writers.append(held_w)
        # A round trip on a link that is not cut: the proxies have had their turn.
        auck_w.write(b"c")
        assert await auck_r.readexactly(1) == b"c"
        nevers = servers["nevers"]
        assert b"".join(nevers.received) == b"ac"
        assert nevers.accepted == 2  # the connection made during the cut is held
        links.heal("lyon")
        assert await lyon_r.readexactly(1) == b"b"
        await nevers.wait(lambda: nevers.accepted == 3)
    finally:
        for w in writers:
            w.close()
        await links.close()
        for srv in listening.values():
            srv.close()
            await srv.wait_closed()


# -- scoring ---------------------------------------------------------------------------

CENTER = (0.0, 0.0)
RADIUS = 1.5
DT = 0.05


def circling_truth(events: list[tuple[float, float]]) -> Truth:
    """Robot 0 drives its 1.5 m circle at 0.15 m/s except during (stop, go) intervals;
    robot 1 stands still on the other side."""
    times = np.arange(0.0, 60.0, DT)
    speed = np.full_like(times, 0.15)
    for stop, go in events:
        speed[(times >= stop) & (times < go)] = 0.0
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)]) / RADIUS
    poses = np.zeros((len(times), 2, 3))
    poses[:, 0, 0] = RADIUS * np.cos(arc)
    poses[:, 0, 1] = RADIUS * np.sin(arc)
    poses[:, 0, 2] = arc + math.pi / 2
    poses[:, 1, 0] = -RADIUS
    header = {"robots": [{"start": [RADIUS, 0.0, math.pi / 2]}, {"start": [-RADIUS, 0.0, 0.0]}]}
    return Truth(header, times, poses, [{"t": 10.2, "robot": "lyon", "hit": "wall"}])


def merged(t: float, current: dict[str, float] | None) -> MergeResult:
    return MergeResult(t, current is not None, {}, {}, "similarity", "", 1.0, current)


def test_the_merge_in_use_is_none_while_the_daemon_is_dead() -> None:
    timeline = merge_timeline([merged(5.0, {"b": 1.0}), merged(20.0, {"b": 1.1})], [10.0])
    assert in_use_at(timeline, 4.0) is None
    assert in_use_at(timeline, 9.0) == {"b": 1.0}
    assert in_use_at(timeline, 15.0) is None
    assert in_use_at(timeline, 21.0) == {"b": 1.1}


def test_motion_finds_the_stop_and_what_was_travelled_meanwhile() -> None:
    truth = circling_truth([(10.5, 30.0)])
    m = Motion.from_truth(truth, 0, CENTER)
    k = m.first_held(m.still(), 10.0, 60.0, 0.3)
    assert k is not None
    assert m.t[k] == pytest.approx(10.5, abs=DT)
    dist, rot = m.travel(10.0, 10.5)
    assert dist == pytest.approx(0.075, abs=0.01)
    assert rot == pytest.approx(math.degrees(0.075 / RADIUS), abs=0.5)
    assert m.moving_before(10.0)
    assert not m.moving_before(29.0)


def test_a_killed_robot_is_scored_from_the_truth_and_the_event_log() -> None:
    """Killed at 10 s, still at 10.5 s, its merge restored at 18 s, driving from 30 s."""
    truth = circling_truth([(10.5, 30.0)])
    true_rotation = truth.merge_angle(0, 1)
    events = [
        {"t": 10.0, "robot": "lyon", "event": "fault", "kind": "kill", "index": 0},
        {"t": 10.05, "robot": "lyon", "event": "died", "how": "killed by SIGKILL"},
        {"t": 10.3, "robot": "lyon", "event": "base_stop", "returncode": 0, "took_s": 0.25},
        {"t": 12.3, "robot": "lyon", "event": "started", "pid": 2},
        {"t": 16.0, "robot": "lyon", "event": "ready", "pid": 2},
        {"t": 59.0, "robot": "lyon", "event": "mission", "mission": {"completed": True}},
        {"t": 59.0, "robot": "*", "event": "leftover_processes", "pids": []},
        {"t": 59.0, "robot": "*", "event": "outcome", "outcome": {"ok": True, "why": ""}},
    ]
    merges = {"lyon": [merged(5.0, {"nevers": true_rotation}), merged(18.0, {"nevers": 2.0})]}
    poses = {
        "lyon": [
            # SLAM thinks it is at 2 cm at 0 s and 0.5 s: 2 cm off, then 5.5 cm behind
            PoseStamped(t, Pose2D(0.02, 0.0, 0.0))
            for t in (0.0, 0.5)
        ]
    }
    section = faults_section(events, truth, ["lyon", "nevers"], merges, poses, CENTER, 0.0)
    (row,) = section["faults"]
    assert row["kind"] == "kill"
    assert row["at_s"] == 10.0
    assert row["still_after_s"] == pytest.approx(0.5, abs=DT)
    assert row["travelled_m"] == pytest.approx(0.075, abs=0.01)
    assert row["collisions"] == 1
    assert row["died_after_s"] == pytest.approx(0.05)
    assert row["base_stop_after_s"] == pytest.approx(0.3)
    assert row["restarts"] == 1
    # Back: on the circle and driving (for a second) with a merge in use: from 30 s.
    assert row["driving_after_s"] == pytest.approx(20.0, abs=DT)
    assert row["back_after_s"] == pytest.approx(20.0, abs=DT)
    assert row["merge_in_use"] == ["nevers"]
    assert row["merge_correct"] is False  # the restored rotation (2 rad) is not the true one
    assert row["slam_before_m"] == pytest.approx((0.02 + 0.055) / 2, abs=1e-3)
    assert row["slam_after_m"] is None  # no pose after it was back
    lyon = section["robots"]["lyon"]
    assert lyon["starts"] == 1
    assert lyon["deaths"] == ["killed by SIGKILL"]
    assert lyon["mission"] == {"completed": True}
    assert section["leftover_processes"] == []
    text = render_faults(section)
    assert "| lyon | kill | 10.0 | – | 0.50 |" in text
    assert "WRONG nevers" in text
